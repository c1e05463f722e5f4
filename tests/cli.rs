//! The `avblip` binary: its JSON contracts and one test per error class,
//! each checking that the message names the culprit.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{Golden, fixture};

fn avblip(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_avblip")).args(args).env("AVBLIP_NUM_THREADS", "2").output().expect("run avblip")
}

fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = avblip(args);
    assert!(out.status.success(), "avblip {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

fn err(args: &[&str]) -> String {
    let out = avblip(args);
    assert!(!out.status.success(), "avblip {args:?} should fail; stdout: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ids(v: &serde_json::Value) -> Vec<u32> {
    v["ids"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect()
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("avblip-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn tokenize_adds_bos_only_when_the_config_says_so() {
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("tokenizer/cases.json")).unwrap()).unwrap();
    let case =
        cases["cases"].as_array().unwrap().iter().find(|c| c["text"].as_str().is_some_and(|t| t.len() > 10)).unwrap();
    let text = case["text"].as_str().unwrap();
    let want: Vec<u32> = case["ids"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
    for dir in ["tokenizer/opt-fast", "tokenizer/opt-slow", "opt/tiny-preln", "opt/tiny-postln"] {
        let v = ok_json(&["tokenize", "--tokenizer", path(&fixture(dir)), "--text", text, "--json"]);
        assert_eq!(ids(&v), want, "{dir}");
    }
    // vocab.json + merges.txt alone: plain GPT-2, no BOS.
    let v = ok_json(&["tokenize", "--tokenizer", path(&fixture("tokenizer/gpt2")), "--text", "Hello world", "--json"]);
    assert_eq!(ids(&v), vec![15496, 995]);
}

#[test]
fn generate_json_matches_the_hf_goldens() {
    for name in ["tiny-preln", "tiny-postln"] {
        let g = Golden::open(&format!("opt/{name}.golden.safetensors"));
        let model = fixture(&format!("opt/{name}"));
        let prompt: Vec<String> = g.ids("p1.input_ids").iter().map(u32::to_string).collect();
        let prompt = prompt.join(",");
        let v = ok_json(&[
            "generate",
            "--model",
            path(&model),
            "--prompt-ids",
            &prompt,
            "--max-new-tokens",
            "16",
            "--json",
        ]);
        assert_eq!(ids(&v), g.ids("p1.greedy.ids"), "{name} greedy");
        assert!(v["text"].is_string());
        let v = ok_json(&[
            "generate",
            "--model",
            path(&model),
            "--prompt-ids",
            &prompt,
            "--max-new-tokens",
            "12",
            "--num-beams",
            "4",
            "--json",
            "--threads",
            "1",
        ]);
        assert_eq!(ids(&v), g.ids("p1.beam4.ids"), "{name} beam");
        // The same prompt as text goes through the model directory's tokenizer.
        let v = ok_json(&[
            "generate",
            "--model",
            path(&model),
            "--prompt",
            "Cut the tomato.",
            "--max-new-tokens",
            "16",
            "--json",
        ]);
        assert_eq!(ids(&v), g.ids("p1.greedy.ids"), "{name} greedy from text");
    }
}

#[test]
fn error_missing_model_directory() {
    let m = err(&["generate", "--model", "/no/such/model", "--prompt", "hi"]);
    assert!(m.contains("/no/such/model") && m.contains("does not exist"), "{m}");
}

#[test]
fn error_directory_without_config() {
    let d = tmpdir("noconfig");
    let m = err(&["generate", "--model", path(&d), "--prompt", "hi"]);
    assert!(m.contains(path(&d)) && m.contains("config.json"), "{m}");
}

#[test]
fn error_unsupported_model_type() {
    let d = tmpdir("llama");
    std::fs::write(d.join("config.json"), r#"{"model_type": "llama"}"#).unwrap();
    let m = err(&["generate", "--model", path(&d), "--prompt", "hi"]);
    assert!(m.contains("\"llama\"") && m.contains("supported: opt, blip-2"), "{m}");
}

#[test]
fn error_prompt_longer_than_positions() {
    let model = fixture("opt/tiny-preln"); // max_position_embeddings = 64
    let long: Vec<String> = (0..60).map(|i| (100 + i).to_string()).collect();
    let m = err(&["generate", "--model", path(&model), "--prompt-ids", &long.join(","), "--max-new-tokens", "16"]);
    assert!(m.contains("60 tokens") && m.contains("64 positions") && m.contains("max_position_embeddings"), "{m}");
}

#[test]
fn error_token_id_outside_vocabulary() {
    let m = err(&["generate", "--model", path(&fixture("opt/tiny-preln")), "--prompt-ids", "2,999999"]);
    assert!(m.contains("999999") && m.contains("vocabulary"), "{m}");
}

#[test]
fn error_missing_tensor_names_it() {
    let d = tmpdir("notensor");
    let src = fixture("opt/tiny-preln");
    std::fs::copy(src.join("config.json"), d.join("config.json")).unwrap();
    // A valid safetensors file holding an unrelated tensor.
    let data = [0u8; 4];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &data).unwrap();
    safetensors::serialize_to_file(vec![("other", view)], None, &d.join("model.safetensors")).unwrap();
    let m = err(&["generate", "--model", path(&d), "--prompt-ids", "2"]);
    assert!(m.contains("embed_tokens.weight") && m.contains(path(&d)), "{m}");
}

#[test]
fn error_no_prompt_and_bad_flags() {
    let m = err(&["generate", "--model", path(&fixture("opt/tiny-preln"))]);
    assert!(m.contains("--prompt"), "{m}");
    let m = err(&["generate", "--model", path(&fixture("opt/tiny-preln")), "--prompt-ids", "2,x"]);
    assert!(m.contains("--prompt-ids"), "{m}");
    let m = err(&["generate", "--model", path(&fixture("opt/tiny-preln")), "--prompt-ids", "2", "--num-beams", "0"]);
    assert!(m.contains("num_beams"), "{m}");
}

#[test]
fn error_missing_tokenizer_directory() {
    let m = err(&["tokenize", "--tokenizer", "/no/such/tok", "--text", "x"]);
    assert!(m.contains("/no/such/tok"), "{m}");
}

#[test]
fn score_reproduces_the_coco_caption_worked_example() {
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("crates/eval/tests/fixtures/spec56.json").unwrap()).unwrap();
    let d = tmpdir("score");
    let (r, h) = (d.join("refs.json"), d.join("hyps.json"));
    std::fs::write(&r, spec["refs"].to_string()).unwrap();
    std::fs::write(&h, spec["hyps"].to_string()).unwrap();
    let v = ok_json(&[
        "score",
        "--refs",
        path(&r),
        "--hyps",
        path(&h),
        "--json",
        "--meteor-data",
        "crates/eval/tests/fixtures/meteor-en.subset.v1.gz",
    ]);
    assert_eq!(v["bleu"][1].as_f64().unwrap(), 0.5349097626152762);
    assert!((v["meteor"].as_f64().unwrap() - 0.38182538731443644).abs() < 1e-12, "{v}");
    assert!(v["segments"]["2"]["bleu2"].is_number());
    // Missing ids are listed.
    std::fs::write(&h, r#"{"1": "pick fish"}"#).unwrap();
    let m = err(&["score", "--refs", path(&r), "--hyps", path(&h), "--no-meteor"]);
    assert!(m.contains('2') && m.contains('3'), "{m}");
}

#[test]
fn bench_accuracy_over_a_texts_file() {
    let model = fixture("opt/tiny-preln");
    let dir = tmpdir("acc-texts");
    let texts = dir.join("texts.txt");
    let lines = ["pick fish from pan, place fish on paper towel", "Now I will stir the soup in the pot."];
    std::fs::write(&texts, format!("{}\n\n  \n{}\n", lines[0], lines[1])).unwrap();
    let tokens: usize = lines
        .iter()
        .map(|t| ids(&ok_json(&["tokenize", "--tokenizer", path(&model), "--text", t, "--json"])).len().min(64))
        .sum();
    let bench = |texts: &Path| -> Vec<String> {
        let args = ["bench", "--shape", path(&model), "--prompt-tokens", "4", "--new-tokens", "2"];
        let acc = ["--accuracy-vs", path(&model), "--accuracy-texts", path(texts), "--json"];
        args.iter().chain(&acc).map(|a| a.to_string()).collect()
    };
    let args = bench(&texts);
    let v = ok_json(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let acc = &v["accuracy"];
    // Blank lines are skipped; every token of the two lines is a position.
    assert_eq!(acc["positions"].as_u64(), Some(tokens as u64), "{acc}");
    assert_eq!(acc["texts"].as_str(), Some(path(&texts)));
    // The model against itself: the same prefill, so the same top-1 everywhere.
    assert_eq!(acc["top1_agreement"].as_f64(), Some(1.0), "{acc}");
    assert_eq!(acc["max_dlogit_rel"].as_f64(), Some(0.0), "{acc}");
    // An empty file is an error that names it.
    let empty = dir.join("empty.txt");
    std::fs::write(&empty, "\n \n").unwrap();
    let args = bench(&empty);
    let m = err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(m.contains("empty.txt") && m.contains("no non-empty line"), "{m}");
    let _ = std::fs::remove_dir_all(&dir);
}
