//! Every load error names the file (or directory) at fault and what was expected.

mod common;

use std::fs;
use std::path::{Path, PathBuf};

use avblip_tokenizer::{Tokenizer, TokenizerError};

/// A fresh scratch directory under the target dir (`CARGO_TARGET_TMPDIR`).
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("avblip-tokenizer-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

const VOCAB: &str = r#"{"a": 0, "b": 1, "ab": 2, "</s>": 3, "Ġ": 4}"#;
const MERGES: &str = "#version: 0.2\na b\n";

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    fs::write(&p, text).unwrap();
    p
}

fn err_of(r: Result<Tokenizer, TokenizerError>) -> (TokenizerError, String) {
    let e = r.expect_err("expected an error");
    let msg = e.to_string();
    (e, msg)
}

#[test]
fn toy_loads() {
    let dir = scratch("toy");
    write(&dir, "vocab.json", VOCAB);
    write(&dir, "merges.txt", MERGES);
    let tok = Tokenizer::from_dir(&dir).unwrap();
    assert_eq!(tok.encode("ab a"), [2, 4, 0]);
    assert!(!tok.adds_bos());
    // No merges file header and a missing trailing newline are fine too.
    write(&dir, "merges.txt", "a b");
    assert_eq!(Tokenizer::from_dir(&dir).unwrap().encode("ab"), [2]);
}

#[test]
fn directory_missing() {
    let dir = scratch("missing").join("no-such-dir");
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::DirMissing { .. }));
    assert!(msg.contains("no-such-dir") && msg.contains("does not exist"), "{msg}");
}

#[test]
fn no_tokenizer_files() {
    let dir = scratch("empty");
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::NoTokenizerFiles { .. }));
    assert!(msg.contains("tokenizer.json") && msg.contains("vocab.json") && msg.contains("merges.txt"), "{msg}");
    assert!(msg.contains(dir.to_str().unwrap()), "{msg}");
    write(&dir, "vocab.json", VOCAB);
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("found only vocab.json"), "{msg}");
}

#[test]
fn unreadable_file() {
    let dir = scratch("unreadable");
    let (e, msg) = err_of(Tokenizer::from_vocab_merges(&dir.join("vocab.json"), &dir.join("merges.txt")));
    assert!(matches!(e, TokenizerError::Io { .. }));
    assert!(msg.contains("cannot read") && msg.contains("vocab.json"), "{msg}");
}

#[test]
fn invalid_json() {
    let dir = scratch("badjson");
    write(&dir, "vocab.json", "{\"a\": 0,");
    write(&dir, "merges.txt", MERGES);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::Json { .. }));
    assert!(msg.contains("vocab.json") && msg.contains("invalid JSON") && msg.contains("line 1"), "{msg}");

    write(&dir, "vocab.json", r#"{"a": "zero"}"#);
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("vocab.json") && msg.contains("u32"), "{msg}");

    write(&dir, "vocab.json", VOCAB);
    write(&dir, "tokenizer_config.json", "not json");
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("tokenizer_config.json") && msg.contains("invalid JSON"), "{msg}");

    let dir = scratch("badjson2");
    write(&dir, "tokenizer.json", "[1, 2");
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("tokenizer.json") && msg.contains("invalid JSON"), "{msg}");
}

#[test]
fn bad_merge_line() {
    let dir = scratch("badmerge");
    write(&dir, "vocab.json", VOCAB);
    write(&dir, "merges.txt", "#version: 0.2\na b\nab\n");
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::BadMergeLine { line: 3, .. }), "{e:?}");
    assert!(
        msg.contains("merges.txt:3") && msg.contains("two space-separated tokens") && msg.contains("\"ab\""),
        "{msg}"
    );
    write(&dir, "merges.txt", "#version: 0.2\na b c\n");
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("merges.txt:2"), "{msg}");
}

#[test]
fn merge_not_in_vocab() {
    let dir = scratch("mergevocab");
    write(&dir, "vocab.json", r#"{"a": 0, "b": 1, "c": 2, "ab": 3}"#);
    write(&dir, "merges.txt", "#version: 0.2\na b\nb c\n");
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::MergeNotInVocab { index: 3, .. }), "{e:?}");
    assert!(msg.contains("merges.txt") && msg.contains("\"bc\"") && msg.contains("not in the vocabulary"), "{msg}");
    write(&dir, "merges.txt", "x b\n");
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("\"x\""), "{msg}");
}

#[test]
fn special_token_not_in_vocab() {
    let dir = scratch("special");
    write(&dir, "vocab.json", VOCAB);
    write(&dir, "merges.txt", MERGES);
    write(&dir, "tokenizer_config.json", r#"{"bos_token": {"content": "<s>"}, "add_bos_token": true}"#);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::SpecialTokenNotInVocab { .. }), "{e:?}");
    assert!(msg.contains("tokenizer_config.json") && msg.contains("bos_token") && msg.contains("\"<s>\""), "{msg}");
    // With a known token the same config works and adds BOS.
    write(
        &dir,
        "tokenizer_config.json",
        r#"{"bos_token": {"content": "</s>"}, "pad_token": "a", "add_bos_token": true}"#,
    );
    let tok = Tokenizer::from_dir(&dir).unwrap();
    assert_eq!(tok.encode("b"), [3, 1]);
    assert_eq!(tok.pad_token_id(), Some(0));
    // The pad token "a" is now special: split out of the text first (so "ab" is not merged) and
    // skipped in decode.
    assert_eq!(tok.encode("ab"), [3, 0, 1]);
    assert_eq!(tok.decode(&[3, 0, 1], true), "b");
}

/// A minimal tokenizer.json around the toy vocabulary.
fn toy_tokenizer_json(model_type: &str, post_processor: &str) -> String {
    format!(
        r#"{{"version": "1.0", "added_tokens": [{{"id": 3, "content": "</s>", "special": true}}],
        "normalizer": null, "pre_tokenizer": {{"type": "ByteLevel", "add_prefix_space": false, "use_regex": true}},
        "post_processor": {post_processor}, "decoder": {{"type": "ByteLevel"}},
        "model": {{"type": "{model_type}", "vocab": {VOCAB}, "merges": [["a", "b"]]}}}}"#
    )
}

#[test]
fn unsupported_model_type() {
    let dir = scratch("wordpiece");
    write(&dir, "tokenizer.json", &toy_tokenizer_json("WordPiece", "null"));
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::UnsupportedModel { .. }), "{e:?}");
    assert!(msg.contains("tokenizer.json") && msg.contains("WordPiece") && msg.contains("BPE"), "{msg}");
}

#[test]
fn unsupported_components() {
    let dir = scratch("unsupported");
    let base = toy_tokenizer_json("BPE", "null");
    let t = base.replace(r#""normalizer": null"#, r#""normalizer": {"type": "NFC"}"#);
    write(&dir, "tokenizer.json", &t);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::Unsupported { .. }), "{e:?}");
    assert!(msg.contains("tokenizer.json") && msg.contains("normalizer") && msg.contains("NFC"), "{msg}");
    let t = base.replace(r#""type": "ByteLevel", "add_prefix_space""#, r#""type": "Whitespace", "add_prefix_space""#);
    write(&dir, "tokenizer.json", &t);
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("pre_tokenizer") && msg.contains("Whitespace") && msg.contains("ByteLevel"), "{msg}");
}

#[test]
fn tokenizer_json_merge_and_template() {
    let dir = scratch("tokjson");
    let tpl = r#"{"type": "TemplateProcessing", "single": [{"SpecialToken": {"id": "</s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
                 "special_tokens": {"</s>": {"id": "</s>", "ids": [3], "tokens": ["</s>"]}}}"#;
    write(&dir, "tokenizer.json", &toy_tokenizer_json("BPE", tpl));
    let tok = Tokenizer::from_dir(&dir).unwrap();
    assert!(tok.adds_bos());
    assert_eq!(tok.bos_token_id(), Some(3));
    assert_eq!(tok.encode("ab a</s>"), [3, 2, 4, 0, 3]);
    assert_eq!(tok.encode_plain("ab"), [2]);
    assert_eq!(tok.decode(&[3, 2, 4, 0, 3], true), "ab a");
    assert_eq!(tok.decode(&[3, 2, 4, 0, 3], false), "</s>ab a</s>");

    // Merges as "a b" strings; a merge whose result is missing names tokenizer.json and its index.
    let t = toy_tokenizer_json("BPE", "null").replace(r#"[["a", "b"]]"#, r#"["a b", "b a"]"#);
    write(&dir, "tokenizer.json", &t);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::MergeNotInVocab { index: 2, .. }), "{e:?}");
    assert!(msg.contains("tokenizer.json") && msg.contains("\"ba\""), "{msg}");
    let t = toy_tokenizer_json("BPE", "null").replace(r#"[["a", "b"]]"#, r#"["ab"]"#);
    write(&dir, "tokenizer.json", &t);
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("tokenizer.json") && msg.contains("model.merges[0]"), "{msg}");
}

#[test]
fn tokenizer_json_preferred_over_vocab_merges() {
    let dir = scratch("prefer");
    write(&dir, "vocab.json", VOCAB);
    write(&dir, "merges.txt", "#version: 0.2\n");
    write(&dir, "tokenizer.json", &toy_tokenizer_json("BPE", "null"));
    // tokenizer.json has the merge a+b, merges.txt has none.
    assert_eq!(Tokenizer::from_dir(&dir).unwrap().encode("ab"), [2]);
}

#[test]
fn special_token_error_names_the_file_that_named_it() {
    let dir = scratch("special-map");
    write(&dir, "vocab.json", VOCAB);
    write(&dir, "merges.txt", MERGES);
    write(&dir, "special_tokens_map.json", r#"{"pad_token": "<pad>"}"#);
    write(&dir, "tokenizer_config.json", r#"{"add_bos_token": false}"#);
    let (_, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(msg.contains("special_tokens_map.json") && msg.contains("pad_token") && msg.contains("\"<pad>\""), "{msg}");
}

#[test]
fn implausible_ids_are_refused() {
    let dir = scratch("bigid");
    write(&dir, "vocab.json", r#"{"a": 0, "b": 4000000000}"#);
    write(&dir, "merges.txt", MERGES);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::Format { .. }), "{e:?}");
    assert!(msg.contains("vocab.json") && msg.contains("\"b\""), "{msg}");
}

#[test]
fn added_tokens_and_strip_flags_from_tokenizer_json() {
    let dir = scratch("added");
    let t = toy_tokenizer_json("BPE", "null").replace(
        r#"{"id": 3, "content": "</s>", "special": true}"#,
        r#"{"id": 3, "content": "</s>", "special": true}, {"id": 7, "content": "<m>", "special": false, "lstrip": true, "rstrip": true}"#,
    );
    write(&dir, "tokenizer.json", &t);
    let tok = Tokenizer::from_dir(&dir).unwrap();
    assert_eq!(tok.vocab_size(), 6);
    assert_eq!(tok.id_to_token(7), Some("<m>"));
    assert_eq!(tok.id_to_token(5), None);
    assert_eq!(tok.encode("ab <m> a"), [2, 7, 0]);
    assert_eq!(tok.decode(&[2, 7, 0, 3], true), "ab<m>a");
    let t = t.replace(r#""rstrip": true}"#, r#""rstrip": true, "single_word": true}"#);
    write(&dir, "tokenizer.json", &t);
    let (e, msg) = err_of(Tokenizer::from_dir(&dir));
    assert!(matches!(e, TokenizerError::Unsupported { .. }), "{e:?}");
    assert!(msg.contains("tokenizer.json") && msg.contains("single_word") && msg.contains("<m>"), "{msg}");
}
