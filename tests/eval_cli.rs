//! `avblip eval` on a three-video dataset made of the fixture videos: the
//! table has one row per entry, and the epoch choice follows the two-half
//! protocol.

mod common;

use std::process::Command;

use common::fixture;

#[test]
fn eval_prints_a_row_per_entry_with_the_two_half_protocol() {
    let d = std::env::temp_dir().join(format!("avblip-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    for v in ["v1", "v2", "v7"] {
        for ext in ["safetensors", "json"] {
            std::fs::copy(fixture(&format!("avblip/videos/{v}.{ext}")), d.join(format!("{v}.{ext}"))).unwrap();
        }
    }
    std::fs::write(d.join("splits.json"), r#"{"train": [], "test": ["v1", "v2", "v7"]}"#).unwrap();
    let ctx = fixture("avblip/avblip-ctx-text");
    let multi = fixture("avblip/avblip-multitask");
    let rows = serde_json::json!([
        {"label": "ctx+text", "actions_models": [ctx, multi], "confirm_models": [multi], "context": "-1,0", "text_sources": "subtitle,description"},
        {"label": "ctx only", "actions_models": [ctx], "confirm_models": [multi], "context": "*,0,*", "text_sources": "none"},
    ]);
    let rows_path = d.join("rows.json");
    std::fs::write(&rows_path, rows.to_string()).unwrap();
    let run = |json: bool| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_avblip"));
        cmd.args(["eval", "--data", d.to_str().unwrap(), "--rows", rows_path.to_str().unwrap(), "--no-meteor"]);
        cmd.args(["--num-beams", "2", "--max-new-tokens", "6"]);
        if json {
            cmd.arg("--json");
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let table: serde_json::Value = serde_json::from_str(&run(true)).unwrap();
    let rows = table.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["actions"]["epochs_chosen"].as_array().unwrap().len(), 2);
    assert!(rows[0]["actions"]["bleu2"].as_f64().unwrap() >= 0.0);
    let md = run(false);
    assert!(md.starts_with("| model | context | text | action BLEU-2"), "{md}");
    assert_eq!(md.lines().count(), 4, "{md}");
}
