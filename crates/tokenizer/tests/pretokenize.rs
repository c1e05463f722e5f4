//! The pre-tokenizer on the ARCH_SPEC §3.2 vectors and on the regex's corner cases.

use avblip_tokenizer::{bytes_to_unicode, pre_tokenize};

fn mapped(pieces: &[&str]) -> Vec<String> {
    let t = bytes_to_unicode();
    pieces.iter().map(|p| p.bytes().map(|b| t[b as usize]).collect()).collect()
}

#[test]
fn arch_spec_vectors() {
    let p = pre_tokenize("pick fish, place fish on towel\n");
    assert_eq!(p, ["pick", " fish", ",", " place", " fish", " on", " towel", "\n"]);
    assert_eq!(mapped(&p), ["pick", "Ġfish", ",", "Ġplace", "Ġfish", "Ġon", "Ġtowel", "Ċ"]);
    assert_eq!(
        pre_tokenize("I'll place the cup  on 2 plates."),
        ["I", "'ll", " place", " the", " cup", " ", " on", " 2", " plates", "."]
    );
    assert_eq!(mapped(&pre_tokenize("cup  on"))[1], "Ġ");
    assert_eq!(pre_tokenize("  leading spaces"), [" ", " leading", " spaces"]);
    assert_eq!(
        pre_tokenize("Okay, I'll pick up the knife."),
        ["Okay", ",", " I", "'ll", " pick", " up", " the", " knife", "."]
    );
}

#[test]
fn whitespace_lookahead() {
    assert_eq!(pre_tokenize(""), Vec::<&str>::new());
    assert_eq!(pre_tokenize(" "), [" "]);
    assert_eq!(pre_tokenize("   "), ["   "]);
    assert_eq!(pre_tokenize("a   "), ["a", "   "]);
    assert_eq!(pre_tokenize("   Hello"), ["  ", " Hello"]);
    assert_eq!(pre_tokenize("\n\nx"), ["\n", "\n", "x"]);
    assert_eq!(pre_tokenize("\n =")[..], ["\n", " ="]);
    assert_eq!(pre_tokenize("a \tb"), ["a", " ", "\t", "b"]);
    assert_eq!(pre_tokenize("a\t b"), ["a", "\t", " b"]);
    assert_eq!(pre_tokenize("x\r\ny"), ["x", "\r", "\n", "y"]);
    assert_eq!(pre_tokenize("x\r\n\r\ny"), ["x", "\r\n\r", "\n", "y"]);
    // U+00A0 and U+3000 are \s; only U+0020 is the optional space before a word.
    assert_eq!(pre_tokenize("a\u{a0}b"), ["a", "\u{a0}", "b"]);
    assert_eq!(pre_tokenize("a \u{a0}b"), ["a", " ", "\u{a0}", "b"]);
    assert_eq!(pre_tokenize("a\u{3000}\u{3000}b"), ["a", "\u{3000}", "\u{3000}", "b"]);
    // U+200B (zero width space) is not White_Space.
    assert_eq!(pre_tokenize("a\u{200b}b"), ["a", "\u{200b}", "b"]);
}

#[test]
fn classes_and_contractions() {
    assert_eq!(pre_tokenize("don't"), ["don", "'t"]);
    assert_eq!(pre_tokenize("IT'S"), ["IT", "'", "S"]);
    assert_eq!(pre_tokenize("we'LL"), ["we", "'", "LL"]);
    assert_eq!(pre_tokenize("'sup"), ["'s", "up"]);
    assert_eq!(pre_tokenize(" 's"), [" '", "s"]);
    assert_eq!(pre_tokenize("!!'s"), ["!!'", "s"]);
    assert_eq!(pre_tokenize("w048 7tuijk"), ["w", "048", " 7", "tuijk"]);
    assert_eq!(pre_tokenize("3.14"), ["3", ".", "14"]);
    assert_eq!(pre_tokenize("½ Ⅻ ٣"), ["½", " Ⅻ", " ٣"]);
    assert_eq!(pre_tokenize("café"), ["café"]);
    assert_eq!(pre_tokenize("e\u{301}t"), ["e", "\u{301}", "t"]);
    assert_eq!(pre_tokenize(" \u{301}"), [" \u{301}"]);
    assert_eq!(pre_tokenize("日本語テキスト"), ["日本語テキスト"]);
    assert_eq!(pre_tokenize(" 🦙.cpp"), [" 🦙.", "cpp"]);
    assert_eq!(pre_tokenize("😶\u{200d}🌫️"), ["😶\u{200d}🌫️"]);
    assert_eq!(pre_tokenize("Привет, мир"), ["Привет", ",", " мир"]);
}

#[test]
fn pieces_cover_the_text() {
    for text in ["a  b\t\n c", "  \u{a0} x!! 'll 12ab", "\r\n\r\n", "z"] {
        assert_eq!(pre_tokenize(text).concat(), text);
    }
}

/// The letter / number / whitespace class of every code point equals the one `tokenizers`
/// (transformers 5's engine) uses, read with the probes of `golden_tokenizer.unicode_classes`.
#[test]
fn classes_match_tokenizers_for_every_code_point() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/tokenizer/unicode-classes.json");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let in_ranges = |key: &str| -> Vec<bool> {
        let mut flags = vec![false; 0x110000];
        for r in doc[key].as_array().unwrap() {
            let (a, b) = (r[0].as_u64().unwrap() as usize, r[1].as_u64().unwrap() as usize);
            flags[a..=b].iter_mut().for_each(|f| *f = true);
        }
        flags
    };
    let (letters, numbers, spaces) = (in_ranges("L"), in_ranges("N"), in_ranges("S"));
    let mut bad = Vec::new();
    let mut buf = String::new();
    for c in (0..=0x10FFFFu32).filter_map(char::from_u32) {
        let i = c as usize;
        let mut probe = |pre: &str, mid: &str, post: &str| {
            buf.clear();
            buf.push_str(pre);
            buf.push_str(mid);
            buf.push_str(post);
            pre_tokenize(&buf).len()
        };
        let cs = c.to_string();
        let is_l = probe("a", &cs, "") == 1;
        let is_n = probe("1", &cs, "") == 1;
        let is_s = c == ' ' || probe("x", &format!("{c}{c}"), "x") == 4;
        if (is_l, is_n, is_s) != (letters[i], numbers[i], spaces[i]) {
            bad.push(format!("U+{:04X}", c as u32));
        }
    }
    assert!(bad.is_empty(), "{} code points differ: {:?}", bad.len(), &bad[..bad.len().min(40)]);
}
