//! GPT-2 byte level: the byte ↔ unicode table and the pre-tokenization regex, by hand.

use unicode_general_category::{GeneralCategory as G, get_general_category};

/// GPT-2's `bytes_to_unicode()`: the printable character that stands for each byte in the
/// vocabulary (ARCH_SPEC §3.2 step 4).
///
/// Bytes `!`..`~`, `¡`..`¬` and `®`..`ÿ` (188 of them) map to the same code point; the other 68
/// bytes (0–32, 127–160, 173), in increasing order, map to U+0100 + n. So space → `Ġ`,
/// `\n` → `Ċ`, tab → `ĉ`.
pub fn bytes_to_unicode() -> [char; 256] {
    let mut table = ['\0'; 256];
    let mut n = 0u32;
    for b in 0..=255u8 {
        let printable = matches!(b, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF);
        table[b as usize] = if printable {
            char::from(b)
        } else {
            let c = char::from_u32(256 + n).expect("U+0100..U+0143 are chars");
            n += 1;
            c
        };
    }
    table
}

/// `\s` of Python's `regex` module: the Unicode `White_Space` property (checked: the same 25
/// code points), which is what `char::is_whitespace` implements.
#[inline]
fn is_space(c: char) -> bool {
    c.is_whitespace()
}

/// `\p{L}`: general category Lu, Ll, Lt, Lm or Lo.
#[inline]
fn is_letter(c: char) -> bool {
    if c.is_ascii() {
        return c.is_ascii_alphabetic();
    }
    matches!(
        get_general_category(c),
        G::UppercaseLetter | G::LowercaseLetter | G::TitlecaseLetter | G::ModifierLetter | G::OtherLetter
    )
}

/// `\p{N}`: general category Nd, Nl or No.
#[inline]
fn is_number(c: char) -> bool {
    if c.is_ascii() {
        return c.is_ascii_digit();
    }
    matches!(get_general_category(c), G::DecimalNumber | G::LetterNumber | G::OtherNumber)
}

/// What the pre-tokenizer regex sees in a character.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Class {
    Space,
    Letter,
    Number,
    Other,
}

#[inline]
fn class(c: char) -> Class {
    if is_space(c) {
        Class::Space
    } else if is_letter(c) {
        Class::Letter
    } else if is_number(c) {
        Class::Number
    } else {
        Class::Other
    }
}

/// Splits `text` the way GPT-2's pattern
/// `'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+` does under
/// `regex.findall` (ARCH_SPEC §3.2 step 3). The pieces cover `text` exactly, in order.
///
/// The alternatives are tried in order at each position, as a backtracking engine does:
/// contractions (lower case only), then an optional U+0020 followed by a run of letters, of
/// numbers, or of other non-space characters, then whitespace. A whitespace run followed by a
/// non-space character gives its last character back (`\s+(?!\S)`), so that character can start
/// the next piece (`"a  b"` → `["a", " ", " b"]`); a single such character is matched alone by the
/// final `\s+`.
///
/// ```
/// use avblip_tokenizer::pre_tokenize;
/// assert_eq!(pre_tokenize("I'll go  now"), ["I", "'ll", " go", " ", " now"]);
/// ```
pub fn pre_tokenize(text: &str) -> Vec<&str> {
    PreTokens { rest: text }.collect()
}

/// Iterator behind [`pre_tokenize`].
pub(crate) struct PreTokens<'a> {
    pub(crate) rest: &'a str,
}

impl<'a> PreTokens<'a> {
    /// Length in bytes of the piece at the start of `s` (non-empty).
    fn piece_len(s: &str) -> usize {
        let mut chars = s.chars();
        let c0 = chars.next().expect("non-empty");
        let c1 = chars.next();

        // 's|'t|'re|'ve|'m|'ll|'d
        if c0 == '\'' {
            let t = &s[1..];
            if t.starts_with(['s', 't', 'm', 'd']) {
                return 2;
            }
            if t.starts_with("re") || t.starts_with("ve") || t.starts_with("ll") {
                return 3;
            }
        }

        //  ?\p{L}+ |  ?\p{N}+ |  ?[^\s\p{L}\p{N}]+
        let (skip, head) = match (c0, c1) {
            (' ', Some(c)) if !is_space(c) => (1, c),
            _ => (0, c0),
        };
        let head_class = class(head);
        if head_class != Class::Space {
            let body = &s[skip..];
            let end = body.char_indices().find(|&(_, c)| class(c) != head_class).map_or(body.len(), |(i, _)| i);
            return skip + end;
        }

        // \s+(?!\S) | \s+
        let mut last_start = 0; // byte offset of the last whitespace char of the run
        let mut end = s.len();
        for (i, c) in s.char_indices() {
            if !is_space(c) {
                end = i;
                break;
            }
            last_start = i;
        }
        if end == s.len() {
            end // the run reaches the end of the text
        } else if last_start > 0 {
            last_start // give the last whitespace char back to the next piece
        } else {
            end // a single whitespace char before a non-space: the final `\s+`
        }
    }
}

impl<'a> Iterator for PreTokens<'a> {
    type Item = &'a str;

    fn next(&mut self) -> Option<&'a str> {
        if self.rest.is_empty() {
            return None;
        }
        let n = Self::piece_len(self.rest);
        let (piece, rest) = self.rest.split_at(n);
        self.rest = rest;
        Some(piece)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_table() {
        let t = bytes_to_unicode();
        assert_eq!(t[b' ' as usize], 'Ġ');
        assert_eq!(t[b'\n' as usize], 'Ċ');
        assert_eq!(t[b'\t' as usize], 'ĉ');
        assert_eq!(t[0x7F], 'ġ');
        assert_eq!(t[0xAD], 'Ń');
        assert_eq!(t[0], 'Ā');
        assert_eq!(t[b'a' as usize], 'a');
        let mut seen: Vec<char> = t.to_vec();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 256);
    }

    #[test]
    fn classes() {
        assert!(is_letter('é') && is_letter('日') && is_letter('ʰ') && !is_letter('\u{301}'));
        assert!(is_number('½') && is_number('Ⅻ') && is_number('٣') && !is_number('a'));
        assert!(is_space('\u{a0}') && is_space('\u{3000}') && is_space('\u{85}') && !is_space('\u{200b}'));
        assert!(!is_space('\u{1c}'), "Python `regex` \\s is White_Space, unlike str.isspace");
    }

    /// Class sizes over all code points: those of `tokenizers` 0.23.3 (Oniguruma), which runs
    /// transformers 5's GPT-2 tokenizer (Unicode 16). Python's `regex` 2026.12.10 follows Unicode
    /// 17 (158172 letters, 2247 numbers); `tests/pretokenize.rs` checks the sets themselves.
    #[test]
    fn class_sizes() {
        let all = || (0..=0x10FFFFu32).filter_map(char::from_u32);
        assert_eq!(all().filter(|&c| is_letter(c)).count(), 141_028);
        assert_eq!(all().filter(|&c| is_number(c)).count(), 1_911);
        assert_eq!(all().filter(|&c| is_space(c)).count(), 25);
    }
}
