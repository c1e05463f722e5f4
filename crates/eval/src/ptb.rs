//! coco-caption's tokenization step: Stanford CoreNLP 3.4.1 `PTBTokenizer -preserveLines
//! -lowerCase` followed by `pycocoevalcap/tokenizer/ptbtokenizer.py`'s punctuation removal.
//!
//! [`ptb_lines`] is a hand-written port of the parts of CoreNLP's `PTBLexer` (a JFlex lexer with
//! default `ptb3Escaping` options) that matter for captions and robot commands. coco writes all
//! captions of one side (all references, or all hypotheses) into **one file**, and the lexer's
//! look-ahead crosses line ends, so use [`ptb_tokenize_batch`] on a whole side in coco's order;
//! [`ptb_tokenize`] is the one-caption case. Rules:
//!
//! * whitespace (space, tab, newline, U+00A0, U+2000-U+200A, U+3000) separates tokens;
//! * punctuation is split off: `, ; : ? ! % & * + = | \ / ~ ^ @ # $`; runs of `?`/`!` stay one
//!   token (`?!`, `??`); `...` (and longer runs of dots) become `...`;
//! * brackets become `-LRB- -RRB- -LSB- -RSB- -LCB- -RCB-` — and `-lowerCase` then lower-cases
//!   them to `-lrb-` etc., which coco's filter (upper-case list) does **not** remove;
//! * quotes: `"` becomes `` `` `` when a letter or digit follows, else `''`; a lone `'` becomes
//!   `` ` `` when a letter follows, else `'`; curly quotes map likewise; `--`, en and em dashes
//!   become `--`;
//! * clitics (REDAUX/SREDAUX): `n't` (`can't` → `ca n't`), `'s 're 've 'll 'd 'm` when followed by
//!   a non-letter (`it'sno` is not split: the `'` becomes a quote), a final `'` (`robots'` →
//!   `robots '`); `cannot gonna gotta wanna lemme gimme` are split (`can not`, `gon na`, ...),
//!   `'tis`/`'twas` → `'t is`; `o'clock`, `d'avignon`, `l'orange`, `c'mon`, `'em`, `'cause`,
//!   `'90s`, `'n'` stay whole, `y'all` → `y' all`;
//! * numbers: `1,000.50`, `3.5`, `10:30`, `.5`, a leading sign (`-2`, `+4`), fractions `1/2` and
//!   `5 7/8` (one token with U+00A0, FRAC); a number with `. , :` inside ends before letters
//!   (`3:00pm` → `3:00 pm`); words keep internal hyphens (`state-of-the-art`; after a hyphen no
//!   `.`), `/` between alphanumerics, `.`/`?`/`!` before a letter (`hello.world`), upper-case
//!   `AT&T`;
//! * final periods: acronyms of single letters (`u.s.`, `e.g.`, `a.m.`) and single letters (`x.`)
//!   keep them; before one of the lexer's sentence-start words (`The`, `Then`, `He`, `It`, `We`,
//!   ... or an SGML tag) an acronym is followed by an extra `.` token and a single letter loses its
//!   period (`x .`); ABBREV1 words (`etc.`, `inc.`, `jan.`, ...) keep the period and add a `.`
//!   before whitespace + (whitespace | upper case); titles (`mr.`, `dr.`, `st.`, `vs.`) keep it;
//!   `no.`, `fig.`, `ca.` ... keep it only before a number;
//! * URLs (`http://`, `www.`), e-mail addresses and SGML-like tags `<tag>` stay whole;
//! * letters are Unicode letters (so `café`, `straße`, `日本語` are words); characters the lexer
//!   cannot tokenize (e.g. emoji outside the BMP) are deleted, as its default `untokenizable=
//!   firstDelete` does.
//!
//! Not ported (outputs may differ from the jar): SGML/HTML entities other than `&amp;`, phone
//! numbers, British→American spelling (off by default in 3.4.1 anyway), abbreviation lists
//! beyond the entries checked against the jar (US states etc.), URLs/e-mails glued to other
//! tokens, `\r`/U+2028 inside a caption (the jar would start a new output line there and shift
//! coco's captions; here they are plain whitespace), and other rare lexer paths. The tests
//! compare this port with the jar on every caption of the committed corpus, 118 tricky lines,
//! 2000 random space-separated lines (all equal) and 2000 adversarial glued lines (140 differ).

/// Tokens coco removes after PTB tokenization (`PUNCTUATIONS` in ptbtokenizer.py).
pub const PUNCTUATIONS: [&str; 17] =
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"];

/// Abbreviations that keep their final period and are followed by an extra `.` token at a
/// sentence end (space, then space or upper case) — the lexer's ABBREV1 (checked against the jar).
const ABBREV1: &[&str] = &[
    "jan", "feb", "mar", "apr", "jun", "jul", "aug", "sep", "sept", "oct", "nov", "dec", "mon", "tue", "tues", "wed",
    "thu", "thurs", "fri", "calif", "ind", "inc", "co", "cos", "corp", "ltd", "plc", "jr", "sr", "bros", "blvd", "rd",
    "esq", "etc", "al", "seq", "ext", "est", "tel", "sq",
];

/// Abbreviations that always keep their final period and never add a `.` (titles; ABBREV2).
const ABBREV2: &[&str] = &[
    "mr", "mrs", "ms", "dr", "drs", "prof", "profs", "sen", "sens", "rep", "reps", "atty", "attys", "lt", "col", "gen",
    "messrs", "gov", "govs", "adm", "rev", "maj", "sgt", "cpl", "pvt", "capt", "st", "ste", "ave", "pres", "lieut",
    "hon", "brig", "cmdr", "comdr", "pfc", "spc", "supt", "supts", "det", "mm", "mme", "mmes", "mlle", "mlles", "vs",
    "dept",
];

/// Abbreviations that keep their period only before a number (`no. 5`, `fig. 3`).
const ABBREV_NUM: &[&str] = &[
    "ca", "fig", "figs", "prop", "no", "nos", "sec", "secs", "sect", "sects", "art", "arts", "para", "paras", "bldg",
    "pp", "op", "approx", "rs",
];

/// Words after which an acronym (`U.S.`, `x.`) is taken as sentence-final: the lexer's
/// `{ACRONYM}/{SPACES}(About|...|You|{SGML})({SPACE}|[?!])` rule (case-sensitive).
const SENTENCE_STARTS: &[&str] = &[
    "About",
    "According",
    "Additionally",
    "After",
    "An",
    "A",
    "As",
    "At",
    "But",
    "Did",
    "During",
    "Earlier",
    "He",
    "Her",
    "Here",
    "How",
    "However",
    "If",
    "In",
    "It",
    "Last",
    "Many",
    "More",
    "Mr.",
    "Ms.",
    "Now",
    "Once",
    "One",
    "Other",
    "Our",
    "She",
    "Since",
    "So",
    "Some",
    "Such",
    "That",
    "The",
    "Their",
    "Then",
    "There",
    "These",
    "They",
    "This",
    "We",
    "When",
    "While",
    "What",
    "Who",
    "Why",
    "Yet",
    "You",
];

/// Whether `chars[i..]` is whitespace, then a [`SENTENCE_STARTS`] word or an SGML tag, then
/// whitespace, `?`, `!` or the end of the line.
fn sentence_start_follows(chars: &[char], i: usize) -> bool {
    let mut j = i;
    while j < chars.len() && is_space(chars[j]) {
        j += 1;
    }
    if j == i || j >= chars.len() {
        return false;
    }
    let rest = &chars[j..];
    let ends_ok = |k: usize| rest.get(k).is_none_or(|&c| is_space(c) || c == '?' || c == '!');
    if rest[0] == '<'
        && let Some(k) = rest.iter().position(|&c| c == '>')
    {
        return rest.get(1).is_some_and(|c| c.is_ascii_alphabetic() || *c == '/') && ends_ok(k + 1);
    }
    SENTENCE_STARTS.iter().any(|w| {
        let wc: Vec<char> = w.chars().collect();
        // JFlex %caseless: the first letter is a case-sensitive class ([T]hen), the rest is caseless
        rest.len() >= wc.len()
            && rest[0] == wc[0]
            && rest[1..wc.len()].iter().zip(&wc[1..]).all(|(a, b)| a.to_lowercase().eq(b.to_lowercase()))
            && ends_ok(wc.len())
    })
}

fn is_space(c: char) -> bool {
    matches!(
        c,
        ' ' | '\t' | '\u{a0}' | '\u{2000}'
            ..='\u{200a}' | '\u{3000}' | '\n' | '\r' | '\u{b}' | '\u{c}' | '\u{85}' | '\u{2028}' | '\u{2029}'
    )
}

fn is_alnum(c: char) -> bool {
    c.is_alphanumeric()
}

/// Tokenize one line as the jar does (before lower-casing and punctuation removal).
pub fn ptb_line(line: &str) -> Vec<String> {
    ptb_text(line).into_iter().map(|(_, t)| t).collect()
}

/// Tokenize `lines` as the jar tokenizes the file `lines.join("\n")`: the lexer sees the whole
/// file, so its look-ahead crosses line ends (a caption ending in `U.S.` or `x.` is tokenized
/// differently when the next caption starts with `The`). Returns the tokens of each line.
pub fn ptb_lines<S: AsRef<str>>(lines: &[S]) -> Vec<Vec<String>> {
    let text = lines.iter().map(|l| l.as_ref()).collect::<Vec<_>>().join("\n");
    let mut out = vec![Vec::new(); lines.len()];
    for (l, t) in ptb_text(&text) {
        if let Some(v) = out.get_mut(l) {
            v.push(t);
        }
    }
    out
}

/// Tokens of a text with the (0-based, `\n`-separated) line each starts on.
fn ptb_text(text: &str) -> Vec<(usize, String)> {
    let chars: Vec<char> = text.chars().collect();
    let mut out: Vec<String> = Vec::new();
    let mut lines_of: Vec<usize> = Vec::new();
    let (mut cur_line, mut tok_line) = (0usize, 0usize);
    let mut i = 0;
    let n = chars.len();
    while i < n {
        lines_of.resize(out.len(), tok_line);
        let c = chars[i];
        if is_space(c) {
            if c == '\n' {
                cur_line += 1;
            }
            i += 1;
            continue;
        }
        tok_line = cur_line;
        let rest: String = chars[i..].iter().collect();
        let lower = rest.to_lowercase();
        // URLs and e-mail addresses
        if lower.starts_with("http://")
            || lower.starts_with("https://")
            || lower.starts_with("ftp://")
            || lower.starts_with("www.")
        {
            let mut j = i;
            while j < n && !is_space(chars[j]) {
                j += 1;
            }
            while j > i + 1 && matches!(chars[j - 1], '.' | ',' | ';' | ':' | '!' | '?' | ')' | '"' | '\'') {
                j -= 1;
            }
            out.push(chars[i..j].iter().collect());
            i = j;
            continue;
        }
        if let Some(len) = email_len(&chars[i..]) {
            out.push(chars[i..i + len].iter().collect());
            i += len;
            continue;
        }
        // SGML-like tag
        if c == '<'
            && i + 1 < n
            && chars[i + 1].is_ascii_alphabetic()
            && let Some(k) = chars[i..].iter().take_while(|&&x| x != '\n').position(|&x| x == '>')
        {
            let inner = &chars[i + 1..i + k];
            if inner.iter().all(|&x| {
                x.is_ascii_alphanumeric() || matches!(x, '_' | ':' | '.' | '-' | ' ' | '=' | '"' | '\'' | '/')
            }) {
                out.push(chars[i..=i + k].iter().collect());
                i += k + 1;
                continue;
            }
        }
        if c == '&' && lower.starts_with("&amp;") {
            out.push("&".into());
            i += 5;
            continue;
        }
        // Quotes
        if c == '"' {
            // opening if a letter or digit follows (as the jar behaves), else closing
            let left = chars.get(i + 1).is_some_and(|&x| is_alnum(x));
            out.push(if left { "``" } else { "''" }.into());
            i += 1;
            continue;
        }
        if c == '\u{201c}' || c == '\u{201e}' || c == '\u{ab}' {
            out.push("``".into());
            i += 1;
            continue;
        }
        if c == '\u{201d}' || c == '\u{bb}' {
            out.push("''".into());
            i += 1;
            continue;
        }
        if c == '`' {
            if i + 1 < n && chars[i + 1] == '`' {
                out.push("``".into());
                i += 2;
            } else {
                out.push("`".into());
                i += 1;
            }
            continue;
        }
        if c == '\'' || c == '\u{2018}' || c == '\u{2019}' {
            // '' as a double quote
            if c == '\'' && i + 1 < n && chars[i + 1] == '\'' {
                out.push("''".into());
                i += 2;
                continue;
            }
            // leading-apostrophe words: '90s, 'tis, 'twas, 'n', 'em, 'cause
            if i + 1 < n && is_alnum(chars[i + 1]) {
                let mut j = i + 1;
                while j < n && chars[j].is_alphabetic() {
                    j += 1;
                }
                let w: String = chars[i + 1..j].iter().collect::<String>().to_lowercase();
                if let Some(p) = ["cause", "em"].iter().find(|p| w.starts_with(**p)) {
                    let j = i + 1 + p.len();
                    out.push(chars[i..j].iter().collect());
                    i = j;
                    continue;
                }
                // a clitic right after a word: ok.1990's -> .1990 's
                if i > 0
                    && is_alnum(chars[i - 1])
                    && clitic(&w).is_some()
                    && !chars.get(j).is_some_and(|x| x.is_alphabetic())
                {
                    out.push(chars[i..j].iter().collect());
                    i = j;
                    continue;
                }
                if (w == "tis" || w == "twas") && !chars.get(j).is_some_and(|&x| is_alnum(x)) {
                    out.push(format!("'{}", chars[i + 1]));
                    out.push(chars[i + 2..j].iter().collect());
                    i = j;
                    continue;
                }
                if w == "n" && j < n && matches!(chars[j], '\'' | '\u{2019}') {
                    out.push(format!("'{}'", chars[i + 1]));
                    i = j + 1;
                    continue;
                }
                // '90s: two digits and an optional s
                let d = chars[i + 1..].iter().take_while(|x| x.is_ascii_digit()).count();
                if d == 2 {
                    let mut j = i + 3;
                    if chars.get(j).is_some_and(|&x| x == 's' || x == 'S') {
                        j += 1;
                    }
                    out.push(chars[i..j].iter().collect());
                    i = j;
                    continue;
                }
            }
            // a lone quote: opening if a letter follows, else closing
            let left = c == '\u{2018}' || (c == '\'' && chars.get(i + 1).is_some_and(|x| x.is_alphabetic()));
            out.push(if left { "`" } else { "'" }.into());
            i += 1;
            continue;
        }
        // Brackets
        let br = match c {
            '(' => Some("-LRB-"),
            ')' => Some("-RRB-"),
            '[' => Some("-LSB-"),
            ']' => Some("-RSB-"),
            '{' => Some("-LCB-"),
            '}' => Some("-RCB-"),
            _ => None,
        };
        if let Some(b) = br {
            out.push(b.into());
            i += 1;
            continue;
        }
        // Dashes
        if matches!(c, '\u{2013}' | '\u{2014}' | '\u{2015}') {
            out.push("--".into());
            i += 1;
            continue;
        }
        if c == '-' || c == '+' {
            // signed number
            let num_start = i + 1 < n
                && (chars[i + 1].is_ascii_digit()
                    || (chars[i + 1] == '.' && i + 2 < n && chars[i + 2].is_ascii_digit()));
            if num_start {
                let j = scan_number(&chars, if chars[i + 1] == '.' { i + 2 } else { i + 1 });
                out.push(chars[i..j].iter().collect());
                i = j;
                continue;
            }
            if c == '-' {
                let mut j = i;
                while j < n && chars[j] == '-' {
                    j += 1;
                }
                out.push(if j - i >= 2 { "--".to_string() } else { "-".to_string() });
                i = j;
                continue;
            }
        }
        // Dots
        if c == '.' {
            if i + 1 < n && chars[i + 1].is_ascii_digit() {
                let j = scan_number(&chars, i + 1);
                out.push(chars[i..j].iter().collect());
                i = j;
                continue;
            }
            let mut j = i;
            while j < n && chars[j] == '.' {
                j += 1;
            }
            out.push(if j - i >= 3 { "...".to_string() } else { ".".to_string() });
            i = if j - i >= 3 { j } else { i + 1 };
            continue;
        }
        if (c == ',' || c == ':')
            && i > 0
            && is_alnum(chars[i - 1])
            && chars.get(i + 1).is_some_and(|x| x.is_ascii_digit())
        {
            // ok1,000 -> ok1 ,000 ; the10:30 -> the10 :30 (NUM may start with a separator)
            let mut j = i + 1;
            while j < n && chars[j].is_ascii_digit() {
                j += 1;
            }
            out.push(chars[i..j].iter().collect());
            i = j;
            continue;
        }
        if c == '\u{2026}' {
            out.push("...".into());
            i += 1;
            continue;
        }
        if c == '?' || c == '!' {
            let mut j = i;
            while j < n && (chars[j] == '?' || chars[j] == '!') {
                j += 1;
            }
            out.push(chars[i..j].iter().collect());
            i = j;
            continue;
        }
        if c.is_ascii_uppercase() {
            let mut j = i;
            while j < n && chars[j].is_ascii_uppercase() {
                j += 1;
            }
            if j < n && chars[j] == '$' && (i == 0 || !is_alnum(chars[i - 1])) {
                out.push(chars[i..=j].iter().collect());
                i = j + 1;
                continue;
            }
        }
        // 5 7/8: whole number, space, fraction -> one token with U+00A0
        if c.is_ascii_digit()
            && let Some(len) = mixed_fraction_len(&chars[i..])
        {
            let tok: String = chars[i..i + len].iter().map(|&c| if c == ' ' { '\u{a0}' } else { c }).collect();
            out.push(tok);
            i += len;
            continue;
        }
        if is_alnum(c) {
            let j = scan_word(&chars, i);
            let word: String = chars[i..j].iter().collect();
            i = j;
            // Final period: acronyms, single letters and known abbreviations keep it.
            let mut word = word;
            let mut extra_dot = false;
            if i < n && chars[i] == '.' && !(i + 1 < n && chars[i + 1] == '.') {
                let wl = word.to_lowercase();
                let after = |k: usize| chars.get(i + k).copied();
                let space_then =
                    |pred: &dyn Fn(char) -> bool| after(1).is_some_and(is_space) && after(2).is_some_and(pred);
                let upper_next = sentence_start_follows(&chars, i + 1);
                let sent_end = space_then(&|c: char| c.is_uppercase() || is_space(c) || c == '<');
                let acronym = wl.contains('.')
                    && wl.split('.').all(|p| p.chars().count() == 1 && p.chars().all(char::is_alphabetic));
                let single = wl.chars().count() == 1 && wl.chars().all(|c| c.is_ascii_alphabetic());
                if acronym {
                    word.push('.');
                    i += 1;
                    extra_dot = upper_next;
                } else if single {
                    if !upper_next {
                        word.push('.');
                        i += 1;
                    }
                } else if ABBREV1.contains(&wl.as_str()) {
                    word.push('.');
                    i += 1;
                    extra_dot = sent_end;
                } else if ABBREV2.contains(&wl.as_str())
                    || (ABBREV_NUM.contains(&wl.as_str())
                        && (space_then(&|c: char| c.is_ascii_digit()) || after(1).is_some_and(|c| c.is_ascii_digit())))
                {
                    word.push('.');
                    i += 1;
                }
            }
            split_word(&word, &mut out);
            if extra_dot {
                out.push(".".into());
            }
            continue;
        }
        if "$#%&*+=|\\/~^@,;:<>".contains(c) || (c as u32) < 0x800 || is_symbol(c) {
            out.push(c.to_string());
            i += 1;
            continue;
        }
        // untokenizable: deleted
        i += 1;
    }
    lines_of.resize(out.len(), tok_line);
    lines_of.into_iter().zip(out).collect()
}

/// `{DIGIT}{1,4} {DIGIT}{1,4}/{DIGIT}{1,4}` (FRAC with a space) at the start of `chars`.
fn mixed_fraction_len(chars: &[char]) -> Option<usize> {
    let digits = |from: usize| chars[from..].iter().take_while(|c| c.is_ascii_digit()).count();
    let a = digits(0);
    if !(1..=4).contains(&a) || chars.get(a) != Some(&' ') {
        return None;
    }
    let b = digits(a + 1);
    if !(1..=4).contains(&b) || chars.get(a + 1 + b) != Some(&'/') {
        return None;
    }
    let c = digits(a + 2 + b);
    let end = a + 2 + b + c;
    if !(1..=4).contains(&c) || chars.get(end).is_some_and(|&x| x.is_ascii_digit() || x == '/') {
        return None;
    }
    Some(end)
}

fn is_symbol(c: char) -> bool {
    matches!(c as u32, 0x2000..=0x2BFF | 0x3000..=0x303F | 0xFF00..=0xFFEF)
}

fn email_len(chars: &[char]) -> Option<usize> {
    let mut j = 0;
    while j < chars.len() && (chars[j].is_ascii_alphanumeric() || matches!(chars[j], '.' | '_' | '-' | '+')) {
        j += 1;
    }
    if j == 0 || j >= chars.len() || chars[j] != '@' {
        return None;
    }
    let mut k = j + 1;
    while k < chars.len() && (chars[k].is_ascii_alphanumeric() || matches!(chars[k], '.' | '-')) {
        k += 1;
    }
    while k > j + 1 && chars[k - 1] == '.' {
        k -= 1;
    }
    let domain: String = chars[j + 1..k].iter().collect();
    if domain.contains('.') && domain.split('.').all(|p| !p.is_empty()) { Some(k) } else { None }
}

/// Length of a clitic (`s`, `re`, `ve`, `ll`, `d`, `m`, `t` of n't handled elsewhere) at the start of
/// `w` if `w` is exactly that clitic.
fn clitic(w: &str) -> Option<usize> {
    match w {
        "s" | "d" | "m" => Some(1),
        "re" | "ve" | "ll" => Some(2),
        _ => None,
    }
}

/// Scan a number starting at `i` (digits, with `.`, `,`, `:` between digits).
fn scan_number(chars: &[char], mut i: usize) -> usize {
    let n = chars.len();
    while i < n {
        let c = chars[i];
        if c.is_ascii_digit()
            || (matches!(c, '.' | ',' | ':')
                && i + 1 < n
                && chars[i + 1].is_ascii_digit()
                && i > 0
                && chars[i - 1].is_ascii_digit())
        {
            i += 1;
        } else {
            break;
        }
    }
    i
}

/// Scan a word or number starting at `i`: alphanumerics joined by internal `-`, `.` (before a
/// letter in words, before a digit in numbers), `/`, `&` (upper case only), `,`/`:` between
/// digits, and `'` where the lexer keeps it (`o'clock`-style prefixes, clitics before a
/// non-letter, `n't`).
fn scan_word(chars: &[char], start: usize) -> usize {
    let n = chars.len();
    let mut i = start;
    // After a `.`/`,`/`:` join the token is a number: letters end it (`3:00pm` -> `3:00` `pm`).
    let mut numeric = false;
    // After a hyphen only alphanumeric runs may follow (`1.5-2.0` -> `1.5-2` `.0`, as the jar).
    let mut hyphenated = false;
    // After an `&` join (THINGA: AT&T) only upper-case letters continue.
    let mut thinga = false;
    while i < n {
        let c = chars[i];
        if is_alnum(c) || c == '\u{ad}' {
            if numeric && !c.is_ascii_digit() {
                return i;
            }
            if thinga && !c.is_ascii_uppercase() {
                return i;
            }
            i += 1;
            continue;
        }
        if numeric && !matches!(c, '.' | ',' | ':' | '-') {
            break;
        }
        let next = chars.get(i + 1).copied();
        let next_alnum = next.is_some_and(is_alnum);
        let prev = if i > start { chars[i - 1] } else { ' ' };
        let so_far = &chars[start..i];
        let all_numeric = so_far.iter().all(|c| c.is_ascii_digit() || matches!(c, '.' | ',' | ':'));
        let ok = match c {
            '-' => {
                let j = next_alnum && is_alnum(prev);
                if j {
                    hyphenated = true;
                    numeric = false;
                }
                j
            }
            '\'' | '\u{2019}' => {
                if !(next_alnum && is_alnum(prev)) || numeric {
                    false
                } else if so_far.len() == 1 && "dDoOlLyYcC".contains(so_far[0]) {
                    true // d'Avignon, o'clock, l'orange, y'all, c'mon
                } else if matches!(prev, 'n' | 'N') && matches!(next, Some('t' | 'T')) {
                    // n't; a digit after it starts a new token (don't3.5 -> do n't 3.5)
                    if chars.get(i + 2).is_some_and(|x| x.is_ascii_digit()) {
                        return i + 2;
                    }
                    true
                } else {
                    // a clitic followed by a non-letter: 's 're 've 'll 'd 'm; the token ends
                    // right after it (I'm3.5 -> I 'm 3.5)
                    let rest: String = chars[i + 1..].iter().take_while(|c| c.is_alphabetic()).collect();
                    let len = rest.chars().count();
                    let after = chars.get(i + 1 + len).copied();
                    if clitic(&rest.to_lowercase()).is_some() && !after.is_some_and(char::is_alphabetic) {
                        return i + 1 + len;
                    }
                    false
                }
            }
            '.' if hyphenated => false,
            '.' => {
                if all_numeric {
                    let j = next.is_some_and(|x| x.is_ascii_digit()) && prev.is_ascii_digit();
                    numeric |= j;
                    j
                } else {
                    next.is_some_and(char::is_alphabetic) && is_alnum(prev)
                }
            }
            '/' => next_alnum && is_alnum(prev),
            // WORD: letters may be joined by [.!?] before a letter (fish?robots, as the jar)
            '?' | '!' => !all_numeric && !hyphenated && next.is_some_and(char::is_alphabetic) && is_alnum(prev),
            // AT&T, Q&A (upper-case letters only: THINGA)
            '&' => {
                let j = next.is_some_and(|x| x.is_ascii_uppercase()) && so_far.iter().all(|x| x.is_ascii_uppercase());
                thinga |= j;
                j
            }
            ',' | ':' => {
                let j = prev.is_ascii_digit() && next.is_some_and(|x| x.is_ascii_digit()) && all_numeric;
                numeric |= j;
                j
            }
            _ => false,
        };
        if ok {
            i += 1;
        } else {
            break;
        }
    }
    i
}

/// Split clitics and the lexer's special words off a scanned word.
fn split_word(word: &str, out: &mut Vec<String>) {
    let lw = word.to_lowercase();
    // Words the lexer splits in two
    for (w, k) in [("cannot", 3), ("gonna", 3), ("gotta", 3), ("wanna", 3), ("lemme", 3), ("gimme", 3)] {
        if lw == w {
            out.push(word[..k].to_string());
            out.push(word[k..].to_string());
            return;
        }
    }
    let norm: String = word.replace('\u{2019}', "'");
    let ln = norm.to_lowercase();
    // no.5 -> no. 5 (numeric-only abbreviation glued to its number)
    if let Some((a, b)) = ln.split_once('.')
        && ABBREV_NUM.contains(&a)
        && !b.is_empty()
        && b.chars().all(|c| c.is_ascii_digit())
    {
        let k = a.len() + 1;
        out.push(norm[..k].to_string());
        out.push(norm[k..].to_string());
        return;
    }
    // rock'n'roll -> rock 'n' roll
    if let Some(pos) = ln.find("'n'")
        && pos > 0
        && pos + 3 < ln.len()
    {
        split_word(&norm[..pos], out);
        out.push(norm[pos..pos + 3].to_string());
        split_word(&norm[pos + 3..], out);
        return;
    }
    // y'all, y'know -> y' all
    if ln.starts_with("y'") && ln.len() > 2 && ln[2..].chars().all(char::is_alphabetic) {
        out.push(norm[..2].to_string());
        out.push(norm[2..].to_string());
        return;
    }
    // n't glued to a following word: don'tthe -> do n'tthe (as the jar)
    if let Some(pos) = ln.find("n't")
        && pos > 0
        && pos + 3 < ln.len()
        && ln[..pos].chars().all(char::is_alphabetic)
    {
        out.push(norm[..pos].to_string());
        out.push(norm[pos..].to_string());
        return;
    }
    let mut tail: Vec<String> = Vec::new();
    let mut cur = norm.clone();
    loop {
        let lc = cur.to_lowercase();
        // n't
        if lc.len() > 3 && lc.ends_with("n't") && lc[..lc.len() - 3].chars().all(char::is_alphabetic) {
            let cut = cur.len() - 3;
            tail.push(cur[cut..].to_string());
            cur.truncate(cut);
            continue;
        }
        // 's 're 've 'll 'd 'm
        if let Some(pos) = lc.rfind('\'') {
            let t = &lc[pos + 1..];
            let head = &lc[..pos];
            if clitic(t).is_some() && !head.is_empty() && !(head.chars().count() == 1 && "dol".contains(head)) {
                tail.push(cur[pos..].to_string());
                cur.truncate(pos);
                continue;
            }
        }
        break;
    }
    if tail.is_empty() {
        out.push(word.to_string());
        return;
    }
    // keep the original spelling (U+2019 apostrophes) of the stem; clitics use '
    out.push(word_prefix(word, &norm, cur.len()));
    out.extend(tail.into_iter().rev());
}

fn word_prefix(word: &str, norm: &str, cut: usize) -> String {
    // `norm` only differs from `word` by U+2019 -> ' (3 bytes -> 1 byte); map the cut back.
    let nchars = norm[..cut].chars().count();
    word.chars().take(nchars).collect()
}

/// The jar's `-preserveLines -lowerCase` output for one line: tokens joined by single spaces.
pub fn ptb_lower_line(line: &str) -> String {
    ptb_line(line).iter().map(|t| t.to_lowercase()).collect::<Vec<_>>().join(" ")
}

/// coco-caption's tokenization of a batch of captions, exactly as `PTBTokenizer.tokenize` runs
/// the jar on them: newlines in captions become spaces, the captions are joined by `\n` into one
/// file (so look-ahead crosses caption boundaries, see [`ptb_lines`]), tokens lower-cased and
/// [`PUNCTUATIONS`] removed. Pass the captions in coco's order (dict order of ids, then each id's
/// captions in order); hypotheses and references are separate batches.
pub fn ptb_tokenize_batch<S: AsRef<str>>(captions: &[S]) -> Vec<String> {
    let lines: Vec<String> = captions.iter().map(|c| c.as_ref().replace('\n', " ")).collect();
    ptb_lines(&lines)
        .into_iter()
        .map(|toks| {
            toks.iter()
                .map(|t| t.to_lowercase())
                .filter(|t| !PUNCTUATIONS.contains(&t.as_str()))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect()
}

/// coco-caption's full tokenization of one caption (a batch of one, see [`ptb_tokenize_batch`]): PTB tokens, lower-cased, with the tokens in
/// [`PUNCTUATIONS`] removed, re-joined by single spaces. Newlines in the caption are spaces
/// (as the Python wrapper replaces them).
pub fn ptb_tokenize(caption: &str) -> String {
    let line = caption.replace('\n', " ");
    ptb_lower_line(&line).split(' ').filter(|w| !PUNCTUATIONS.contains(w)).collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_examples() {
        assert_eq!(ptb_tokenize("pick fish, place fish on the towel"), "pick fish place fish on the towel");
        assert_eq!(ptb_tokenize("Pick the fish and place it on the towel."), "pick the fish and place it on the towel");
        assert_eq!(ptb_lower_line("don't put the robot's cup"), "do n't put the robot 's cup");
    }
}
