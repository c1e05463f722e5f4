//! The corpus of `cases.json`, written by `weights-tools/avblip_tools/golden_tokenizer.py` with
//! transformers (checked there against the slow GPT2Tokenizer algorithm too).

mod common;

use avblip_tokenizer::Tokenizer;
use serde_json::Value;

struct Case {
    text: String,
    ids: Vec<u32>,
    ids_plain: Vec<u32>,
    decoded: String,
    decoded_with_special: String,
}

fn cases(section: &str) -> Vec<Case> {
    let text = std::fs::read_to_string(common::fixtures().join("cases.json")).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let ids = |v: &Value| -> Vec<u32> { v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect() };
    doc[section]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| Case {
            text: c["text"].as_str().unwrap().to_owned(),
            ids: ids(&c["ids"]),
            ids_plain: ids(&c["ids_plain"]),
            decoded: c["decoded"].as_str().unwrap().to_owned(),
            decoded_with_special: c["decoded_with_special"].as_str().unwrap().to_owned(),
        })
        .collect()
}

fn check(tok: &Tokenizer, cases: &[Case], label: &str) {
    assert!(cases.len() >= 150, "{label}: only {} cases", cases.len());
    let mut failures = Vec::new();
    for c in cases {
        let ids = tok.encode(&c.text);
        let plain = tok.encode_plain(&c.text);
        let dec = tok.decode(&c.ids, true);
        let dec_sp = tok.decode(&c.ids, false);
        if ids != c.ids || plain != c.ids_plain || dec != c.decoded || dec_sp != c.decoded_with_special {
            failures.push(format!(
                "{:?}\n  ids  want {:?}\n       got  {:?}\n  plain want {:?}\n        got  {:?}\n  decoded want {:?} got {:?}\n  with special want {:?} got {:?}",
                c.text, c.ids, ids, c.ids_plain, plain, c.decoded, dec, c.decoded_with_special, dec_sp
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{label}: {} of {} cases differ:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}

fn opt(dir: &str) -> Tokenizer {
    let t0 = std::time::Instant::now();
    let tok = Tokenizer::from_dir(&common::fixtures().join(dir)).unwrap();
    eprintln!("load {dir}: {:?}", t0.elapsed());
    tok
}

fn check_opt_settings(tok: &Tokenizer) {
    assert_eq!(tok.bos_token_id(), Some(2));
    assert_eq!(tok.eos_token_id(), Some(2));
    assert_eq!(tok.pad_token_id(), Some(1));
    assert!(tok.adds_bos());
    assert_eq!(tok.vocab_size(), 50265);
    assert_eq!(tok.token_to_id("Ċ"), Some(50118));
    assert_eq!(tok.id_to_token(2), Some("</s>"));
    assert_eq!(tok.id_to_token(0), Some("<s>"));
    assert_eq!(tok.id_to_token(50265), None);
}

#[test]
fn opt_fast_matches_transformers() {
    let tok = opt("opt-fast");
    check_opt_settings(&tok);
    check(&tok, &cases("cases"), "opt-fast");
}

#[test]
fn opt_slow_matches_transformers() {
    let tok = opt("opt-slow");
    check_opt_settings(&tok);
    check(&tok, &cases("cases"), "opt-slow");
}

#[test]
fn gpt2_matches_transformers() {
    let dir = common::fixtures().join("gpt2");
    let tok = Tokenizer::from_vocab_merges(&dir.join("vocab.json"), &dir.join("merges.txt")).unwrap();
    check(&tok, &cases("gpt2_cases"), "gpt2 (from_vocab_merges)");
    let tok = Tokenizer::from_dir(&dir).unwrap();
    check(&tok, &cases("gpt2_cases"), "gpt2 (from_dir)");
}

#[test]
fn arch_spec_example() {
    // ARCH_SPEC §3.2: tokenizer("pick fish, place fish on towel\n").input_ids == [2, ..., 50118].
    let tok = opt("opt-slow");
    let ids = tok.encode("pick fish, place fish on towel\n");
    assert_eq!(ids.first(), Some(&2));
    assert_eq!(ids.last(), Some(&50118));
    assert_eq!(&ids[1..], tok.encode_plain("pick fish, place fish on towel\n").as_slice());
}

#[test]
fn encode_from_several_threads() {
    let tok = opt("opt-fast");
    let all = cases("cases");
    std::thread::scope(|s| {
        for part in all.chunks(all.len().div_ceil(4)) {
            let tok = &tok;
            s.spawn(move || {
                for _ in 0..3 {
                    for c in part {
                        assert_eq!(tok.encode(&c.text), c.ids);
                    }
                }
            });
        }
    });
}

#[test]
fn long_input_is_not_quadratic() {
    let tok = opt("opt-slow");
    // 100 KB of ordinary text, plus 100 KB pre-tokens with no break (letters, spaces, digits).
    let sentence = "Pick fish, place fish on paper towel; then it's done.\n";
    let text: String = sentence.repeat(100_000 / sentence.len() + 1);
    let letters = "ab".repeat(50_000);
    let spaces = " ".repeat(100_000) + "x";
    let digits = "7".repeat(100_000);
    let t0 = std::time::Instant::now();
    let ids = tok.encode_plain(&text);
    let n_letters = tok.encode_plain(&letters).len();
    let n_spaces = tok.encode_plain(&spaces).len();
    let n_digits = tok.encode_plain(&digits).len();
    let elapsed = t0.elapsed();
    eprintln!("encode of 4 x 100 KB: {elapsed:?}");
    assert!(ids.len() > 10_000 && n_letters > 0 && n_spaces > 0 && n_digits > 0);
    assert_eq!(tok.decode(&ids, false), text);
    assert_eq!(tok.decode(&tok.encode_plain(&letters), false), letters);
    assert!(elapsed.as_secs_f64() < 1.0, "400 KB took {elapsed:?}");
}

fn doc() -> Value {
    serde_json::from_str(&std::fs::read_to_string(common::fixtures().join("cases.json")).unwrap()).unwrap()
}

fn id_list(v: &Value) -> Vec<u32> {
    v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect()
}

/// A scratch directory (under `CARGO_TARGET_TMPDIR`) for copies of fixture files.
fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("avblip-tokenizer-hf-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn add_prefix_space_matches_transformers() {
    let doc = doc();
    let cases = doc["prefix_space_cases"].as_array().unwrap();
    assert!(cases.len() > 100);
    let src = common::fixtures();

    // vocab.json + merges.txt with add_prefix_space in tokenizer_config.json.
    let slow = scratch("prefix-slow");
    for f in ["vocab.json", "merges.txt", "special_tokens_map.json"] {
        std::fs::copy(src.join("opt-slow").join(f), slow.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(src.join("opt-slow/tokenizer_config.json")).unwrap();
    let mut cfg: Value = serde_json::from_str(&cfg).unwrap();
    cfg["add_prefix_space"] = Value::Bool(true);
    std::fs::write(slow.join("tokenizer_config.json"), cfg.to_string()).unwrap();

    // tokenizer.json whose ByteLevel pre-tokenizer has add_prefix_space.
    let fast = scratch("prefix-fast");
    let tj = std::fs::read_to_string(src.join("opt-fast/tokenizer.json")).unwrap();
    let mut tj: Value = serde_json::from_str(&tj).unwrap();
    tj["pre_tokenizer"]["add_prefix_space"] = Value::Bool(true);
    std::fs::write(fast.join("tokenizer.json"), tj.to_string()).unwrap();
    std::fs::copy(src.join("opt-fast/tokenizer_config.json"), fast.join("tokenizer_config.json")).unwrap();

    for dir in [&slow, &fast] {
        let tok = Tokenizer::from_dir(dir).unwrap();
        for c in cases {
            let text = c["text"].as_str().unwrap();
            assert_eq!(tok.encode(text), id_list(&c["ids"]), "{dir:?}: {text:?}");
            assert_eq!(tok.encode_plain(text), id_list(&c["ids_plain"]), "{dir:?}: {text:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&slow);
    let _ = std::fs::remove_dir_all(&fast);
}

#[test]
fn decode_of_arbitrary_ids_matches_transformers() {
    let doc = doc();
    let cases = doc["decode_cases"].as_array().unwrap();
    assert!(cases.len() > 100);
    for dir in ["opt-fast", "opt-slow"] {
        let tok = opt(dir);
        for c in cases {
            let ids = id_list(&c["ids"]);
            assert_eq!(tok.decode(&ids, true), c["decoded"].as_str().unwrap(), "{dir}: {ids:?}");
            assert_eq!(tok.decode(&ids, false), c["decoded_with_special"].as_str().unwrap(), "{dir}: {ids:?}");
        }
    }
}

/// OPT with `<image>` (special, 50265), `日本` and `Ġzz` added past the vocabulary, through
/// `tokenizer.json` `added_tokens` and through `added_tokens_decoder` of `tokenizer_config.json`.
#[test]
fn added_tokens_past_the_vocabulary_match_transformers() {
    let doc = doc();
    let section = &doc["added_tokens"];
    let src = common::fixtures();

    let fast = scratch("added-fast");
    let tj = std::fs::read_to_string(src.join("opt-fast/tokenizer.json")).unwrap();
    let mut tj: Value = serde_json::from_str(&tj).unwrap();
    tj["added_tokens"] = section["added_tokens"].clone();
    std::fs::write(fast.join("tokenizer.json"), tj.to_string()).unwrap();
    std::fs::copy(src.join("opt-fast/tokenizer_config.json"), fast.join("tokenizer_config.json")).unwrap();

    let slow = scratch("added-slow");
    for f in ["vocab.json", "merges.txt", "special_tokens_map.json"] {
        std::fs::copy(src.join("opt-slow").join(f), slow.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(src.join("opt-slow/tokenizer_config.json")).unwrap();
    let mut cfg: Value = serde_json::from_str(&cfg).unwrap();
    cfg["added_tokens_decoder"] = section["added_tokens_decoder"].clone();
    std::fs::write(slow.join("tokenizer_config.json"), cfg.to_string()).unwrap();

    for dir in [&fast, &slow] {
        let tok = Tokenizer::from_dir(dir).unwrap();
        assert_eq!(tok.vocab_size() as u64, section["vocab_size"].as_u64().unwrap(), "{dir:?}");
        assert_eq!(tok.token_to_id("<image>"), Some(50265));
        assert_eq!(tok.id_to_token(50266), Some("日本"));
        for c in section["cases"].as_array().unwrap() {
            let text = c["text"].as_str().unwrap();
            let ids = id_list(&c["ids"]);
            assert_eq!(tok.encode(text), ids, "{dir:?}: {text:?}");
            assert_eq!(tok.encode_plain(text), id_list(&c["ids_plain"]), "{dir:?}: {text:?}");
            assert_eq!(tok.decode(&ids, true), c["decoded"].as_str().unwrap(), "{dir:?}: {text:?}");
            assert_eq!(tok.decode(&ids, false), c["decoded_with_special"].as_str().unwrap(), "{dir:?}: {text:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&fast);
    let _ = std::fs::remove_dir_all(&slow);
}
