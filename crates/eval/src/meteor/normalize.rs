//! METEOR 1.5's `-norm` text normalization for English
//! (`edu.cmu.meteor.util.Normalizer.normalizeLine(line, LANG_EN, keepPunctuation = true)`),
//! ported from the coco jar's bytecode: the same regular expressions (read from the class's
//! static fields), applied in the same order, then the non-breaking-prefix pass.
//!
//! Java regex details carried over: `\s` is ASCII `[ \t\n\x0B\f\r]`, `\p{Digit}` is `[0-9]`,
//! `\p{Lower}` is `[a-z]`; `replaceAll` is leftmost, non-overlapping (as `regex::replace_all`).

use std::collections::HashMap;
use std::sync::OnceLock;

use regex::Regex;

/// Letters as the Normalizer's `alpha` constant.
const ALPHA: &str = "A-Za-z\u{160}\u{17d}\u{161}\u{17e}\u{178}\u{c0}-\u{d6}\u{d8}-\u{f6}\u{f8}-\u{17e}\u{400}-\u{4ff}\u{500}-\u{527}\u{a640}-\u{a66e}\u{a67e}-\u{a697}\u{1d00}-\u{1d7f}";

struct Patterns {
    sep_other: Regex,
    multi_dot: Regex,
    multi_dot2: Regex,
    comma: Regex,
    comma2: Regex,
    comma3: Regex,
    quote_norm: Regex,
    quote_norm2: Regex,
    rm_dash: Regex,
    cont_en: Regex,
    cont_en2: Regex,
    cont_en3: Regex,
    cont_en4: Regex,
    cont_en5: Regex,
    nbp1: Regex,
    nbp2: Regex,
    nbp3: Regex,
    white: Regex,
}

fn patterns() -> &'static Patterns {
    static P: OnceLock<Patterns> = OnceLock::new();
    P.get_or_init(|| {
        let a = ALPHA;
        let an = format!("0-9{ALPHA}");
        let re = |s: &str| Regex::new(s).expect("valid normalizer regex");
        Patterns {
            // ([^{alnum}\s\.\'\`\,\-\‘\’])
            sep_other: re(&format!("([^{an} \\t\\n\\x0B\\x0C\\r\\.'`,\\-\u{2018}\u{2019}])")),
            multi_dot: re(r"\.([\.]+)"),
            multi_dot2: re(r"DOTMULTI\.([^\.])"),
            comma: re("([^0-9])[,]([^0-9])"),
            comma2: re("([0-9])[,]([^0-9])"),
            comma3: re("([^0-9])[,]([0-9])"),
            quote_norm: re("([`\u{2018}\u{2019}])"),
            quote_norm2: re("([\u{201c}\u{201d}]|'')"),
            rm_dash: re(&format!("([{an}\\.])[\\-]([{an}])")),
            cont_en: re(&format!("([^{a}])[']([^{a}])")),
            cont_en2: re(&format!("([^{a}0-9])[']([{a}])")),
            cont_en3: re(&format!("([{a}])[']([^{a}])")),
            cont_en4: re(&format!("([{a}])[']([{a}])")),
            cont_en5: re("([0-9])[']([s])"),
            nbp1: re(&format!("[{a}]")),
            nbp2: re("^[a-z]"),
            nbp3: re("^[0-9]+"),
            white: re("[ \u{2000}-\u{200a}\u{202f}\u{205f}\u{3000}\u{a0}]+"),
        }
    })
}

/// Non-breaking prefixes (`nonbreaking/english.prefixes`): prefix -> 1 (always) or 2 (numeric only).
#[derive(Debug, Clone, Default)]
pub struct NonBreakingPrefixes {
    map: HashMap<String, u8>,
}

impl NonBreakingPrefixes {
    /// Parse the prefix file as `Normalizer.nbpList` does: first whitespace token of each line,
    /// lines starting with `#` skipped, a second token `#NUMERIC_ONLY#` marks numeric-only prefixes.
    pub fn parse(text: &str) -> Self {
        let mut map = HashMap::new();
        for line in java_lines(text) {
            let mut toks = java_tokens(line);
            let Some(first) = toks.next() else { continue };
            if first.starts_with('#') {
                continue;
            }
            let mut v = 1;
            if toks.next() == Some("#NUMERIC_ONLY#") {
                v = 2;
            }
            map.insert(first.to_string(), v);
        }
        NonBreakingPrefixes { map }
    }

    fn get(&self, k: &str) -> Option<u8> {
        self.map.get(k).copied()
    }
}

/// Lines as Java's `BufferedReader.readLine` yields them (`\n`, `\r` or `\r\n` terminators).
pub(crate) fn java_lines(text: &str) -> impl Iterator<Item = &str> {
    let mut rest = text;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        match rest.find(['\n', '\r']) {
            Some(i) => {
                let line = &rest[..i];
                let skip = if rest[i..].starts_with("\r\n") { 2 } else { 1 };
                rest = &rest[i + skip..];
                Some(line)
            }
            None => {
                let line = rest;
                rest = "";
                Some(line)
            }
        }
    })
}

/// Tokens as Java's `new StringTokenizer(s)` yields them (delimiters `" \t\n\r\f"`).
pub(crate) fn java_tokens(s: &str) -> impl Iterator<Item = &str> {
    s.split([' ', '\t', '\n', '\r', '\u{c}']).filter(|t| !t.is_empty())
}

/// Java's `String.trim()`: strips code units `<= U+0020` at both ends.
pub(crate) fn java_trim(s: &str) -> &str {
    s.trim_matches(|c: char| c <= ' ')
}

fn replace_all(re: &Regex, s: &str, rep: &str) -> String {
    re.replace_all(s, rep).into_owned()
}

/// `Normalizer.normalizeLine(line, LANG_EN, true)` (the coco jar's `-norm` for `-l en`).
pub fn normalize_line(line: &str, nbp: &NonBreakingPrefixes) -> String {
    let p = patterns();
    let mut s = format!(" {line} ");
    s = replace_all(&p.sep_other, &s, " ${1} ");
    s = replace_all(&p.multi_dot, &s, " DOTMULTI${1}");
    while s.contains("DOTMULTI.") {
        s = replace_all(&p.multi_dot2, &s, "DOTDOTMULTI ${1}");
        s = s.replace("DOTMULTI.", "DOTDOTMULTI");
    }
    s = replace_all(&p.comma, &s, "${1} , ${2}");
    s = replace_all(&p.comma2, &s, "${1} , ${2}");
    s = replace_all(&p.comma3, &s, "${1} , ${2}");
    s = replace_all(&p.quote_norm, &s, "'");
    s = replace_all(&p.quote_norm2, &s, " \" ");
    s = s.replace('\u{2013}', "-");
    s = s.replace("--", "-");
    s = replace_all(&p.rm_dash, &s, "${1} ${2}");
    // English contractions
    s = replace_all(&p.cont_en, &s, "${1} ' ${2}");
    s = replace_all(&p.cont_en2, &s, "${1} ' ${2}");
    s = replace_all(&p.cont_en3, &s, "${1} ' ${2}");
    s = replace_all(&p.cont_en4, &s, "${1} '${2}");
    s = replace_all(&p.cont_en5, &s, "${1} '${2}");
    // Non-breaking prefixes
    let words: Vec<&str> = java_tokens(&s).collect();
    let mut out = String::with_capacity(s.len() + 8);
    for (i, w) in words.iter().enumerate() {
        // length() > 1 in UTF-16 units; '.' is one unit so a char count test is equivalent
        // except for a single astral char (2 units) which cannot end with '.'.
        if w.chars().count() > 1 && w.ends_with('.') {
            let pre = &w[..w.len() - 1];
            let val = nbp.get(pre);
            let next = words.get(i + 1);
            if pre.contains('.') && p.nbp1.is_match(pre) {
                out.push_str(&w.replace('.', ""));
            } else if val == Some(1)
                || next.is_some_and(|n| p.nbp2.is_match(n))
                || (val == Some(2) && next.is_some_and(|n| p.nbp3.is_match(n)))
            {
                // known prefix, next word lower-case, or numeric-only prefix before a number
                out.push_str(w);
            } else {
                out.push_str(pre);
                out.push_str(" .");
            }
        } else {
            out.push_str(w);
        }
        out.push(' ');
    }
    s = out;
    while s.contains("DOTDOTMULTI") {
        s = s.replace("DOTDOTMULTI", "DOTMULTI.");
    }
    s = s.replace("DOTMULTI", ".");
    s = replace_all(&p.white, &s, " ");
    java_trim(&s).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_punctuation_as_tokens() {
        let nbp = NonBreakingPrefixes::default();
        assert_eq!(normalize_line("pick fish, place fish on towel", &nbp), "pick fish , place fish on towel");
        assert_eq!(normalize_line("wait... ok.", &nbp), "wait ... ok .");
        assert_eq!(normalize_line("don't", &nbp), "don 't");
    }
}
