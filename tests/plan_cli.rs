//! `avblip plan` end to end: JSON Lines per clip equal to the reference
//! tokens, and every bad-input case reported by clip and tensor while the
//! other clips are still planned.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use avblip_loader::SafetensorsFile;
use common::{Golden, fixture};
use safetensors::tensor::TensorView;

fn avblip(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_avblip")).args(args).output().expect("run avblip")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// Writes a copy of video v7 with `edit` applied to its tensors.
fn edited_video(name: &str, edit: impl Fn(&mut Vec<(String, Vec<usize>, Vec<f32>)>)) -> PathBuf {
    let src = SafetensorsFile::open(&fixture("avblip/videos/v7.safetensors")).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = src
        .names()
        .map(|n| (n.to_string(), src.info(n).unwrap().shape.clone(), src.f32(n).unwrap().unwrap().as_slice().to_vec()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit(&mut tensors);
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.into_iter().map(|(n, sh, v)| (n, sh, v.iter().flat_map(|x| x.to_le_bytes()).collect())).collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(n, sh, b)| (n.clone(), TensorView::new(safetensors::Dtype::F32, sh.clone(), b).unwrap()))
        .collect();
    let meta: HashMap<String, String> = src.metadata().clone().into_iter().collect();
    let out = std::env::temp_dir().join(format!("avblip-plan-{}-{name}.safetensors", std::process::id()));
    safetensors::serialize_to_file(views, Some(meta), &out).unwrap();
    out
}

#[test]
fn plan_json_lines_match_the_reference_tokens() {
    let g = Golden::open("avblip/avblip-multitask.golden.safetensors");
    let model = fixture("avblip/avblip-multitask");
    let out = avblip(&[
        "plan",
        "--model",
        s(&model),
        "--video",
        s(&fixture("avblip/videos/v7.safetensors")),
        "--text",
        s(&fixture("avblip/videos/v7.json")),
        "--context=-2,-1,0,+1,+2",
        "--text-sources",
        "subtitle,description",
        "--num-beams",
        "4",
        "--max-new-tokens",
        "10",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let plans = lines(&out);
    assert_eq!(plans.len(), 7);
    let tok = avblip_tokenizer::Tokenizer::from_dir(&model).unwrap();
    for (c, p) in plans.iter().enumerate() {
        assert_eq!(p["clip"], c);
        let want = tok.decode(&g.ids(&format!("v7.c{c}.m2_m1_0_p1_p2.subdesc.actions.beam4.ids")), true);
        assert_eq!(p["actions_text"].as_str().unwrap(), want.trim(), "clip {c} actions");
        let want = tok.decode(&g.ids(&format!("v7.c{c}.m2_m1_0_p1_p2.subdesc.confirmation.beam4.ids")), true);
        assert_eq!(p["confirmation"].as_str().unwrap(), want.trim(), "clip {c} confirmation");
        assert!(p["actions"].is_array());
        assert!(p["segment"].is_array());
    }
}

#[test]
fn two_separate_models_plan_too() {
    let out = avblip(&[
        "plan",
        "--actions-model",
        s(&fixture("avblip/avblip-ctx-text")),
        "--confirm-model",
        s(&fixture("avblip/avblip-multitask")),
        "--video",
        s(&fixture("avblip/videos/v2.safetensors")),
        "--text",
        s(&fixture("avblip/videos/v2.json")),
        "--json",
        "--num-beams",
        "2",
        "--max-new-tokens",
        "5",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(lines(&out).len(), 2);
}

fn bad_clip_case(name: &str, edit: impl Fn(&mut Vec<(String, Vec<usize>, Vec<f32>)>), expect: &[&str]) {
    let video = edited_video(name, edit);
    let out = avblip(&[
        "plan",
        "--model",
        s(&fixture("avblip/avblip-multitask")),
        "--video",
        s(&video),
        "--json",
        "--max-new-tokens",
        "4",
        "--num-beams",
        "1",
    ]);
    assert!(!out.status.success(), "{name}: a bad clip must give a non-zero exit");
    let plans = lines(&out);
    assert_eq!(plans.len(), 7, "{name}: every clip gets a line");
    let err = plans[3]["error"].as_str().unwrap_or_else(|| panic!("{name}: clip 3 should have an error: {}", plans[3]));
    for e in expect {
        assert!(err.contains(e), "{name}: `{err}` should mention `{e}`");
    }
    for (c, p) in plans.iter().enumerate().filter(|(c, _)| *c != 3) {
        assert!(p["error"].is_null() && p["actions_text"].is_string(), "{name}: clip {c} should be planned: {p}");
    }
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("1 of 7 clips"), "{name}: {stderr}");
}

#[test]
fn wrong_feature_width_is_reported_by_clip_and_tensor() {
    bad_clip_case(
        "width",
        |t| {
            let e = t.iter_mut().find(|(n, _, _)| n == "clip.3.audio").unwrap();
            let frames = e.1[0];
            e.1 = vec![frames, 5];
            e.2 = vec![0.5; frames * 5];
        },
        &["clip 3", "clip.3.audio", "expected [frames, 16]"],
    );
}

#[test]
fn nan_and_inf_features_are_reported() {
    bad_clip_case(
        "nan",
        |t| t.iter_mut().find(|(n, _, _)| n == "clip.3.video").unwrap().2[5] = f32::NAN,
        &["clip 3", "clip.3.video", "non-finite"],
    );
    bad_clip_case(
        "inf",
        |t| t.iter_mut().find(|(n, _, _)| n == "clip.3.image").unwrap().2[0] = f32::INFINITY,
        &["clip.3.image", "non-finite"],
    );
}

#[test]
fn zero_frames_are_reported() {
    bad_clip_case(
        "zero",
        |t| {
            for e in t.iter_mut().filter(|(n, _, _)| n == "clip.3.video" || n == "clip.3.image") {
                e.1[0] = 0;
                e.2.clear();
            }
        },
        &["clip 3", "clip.3.video", "zero frames"],
    );
}

#[test]
fn bad_context_spec_and_mismatched_model() {
    let video = fixture("avblip/videos/v1.safetensors");
    let out =
        avblip(&["plan", "--model", s(&fixture("avblip/avblip-multitask")), "--video", s(&video), "--context=0,-1"]);
    let m = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && m.contains("invalid context spec \"0,-1\"") && m.contains("must increase"), "{m}");
    // A single-task model cannot serve the other task.
    let out = avblip(&["plan", "--model", s(&fixture("avblip/avblip-base")), "--video", s(&video)]);
    let m = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && m.contains("trained for `confirmation`"), "{m}");
    // A baseline model cannot run a context spec: reported per clip.
    let out = avblip(&[
        "plan",
        "--actions-model",
        s(&fixture("avblip/avblip-ctx-text")),
        "--confirm-model",
        s(&fixture("avblip/avblip-base")),
        "--video",
        s(&video),
        "--context=-1,0",
        "--json",
    ]);
    assert!(!out.status.success());
    let m = String::from_utf8_lossy(&out.stdout);
    assert!(m.contains("long-context branch"), "{m}");
}

#[test]
fn the_shipped_demo_plans_with_known_primitives() {
    let out = avblip(&["plan", "--demo", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = lines(&out);
    let clips: Vec<_> = lines.iter().filter(|l| l.get("clip").is_some()).collect();
    assert_eq!(clips.len(), 5);
    let steps: Vec<&serde_json::Value> = clips.iter().flat_map(|c| c["actions"].as_array().unwrap().iter()).collect();
    let known = steps.iter().filter(|s| s["known"] == true).count();
    assert!(known * 10 >= steps.len() * 9, "only {known} of {} steps use the 12 primitives", steps.len());
    assert!(clips.iter().all(|c| c["reference_actions"].is_string() && c["confirmation"].is_string()));
    let scores = lines.last().unwrap();
    assert!(scores["video_scores"]["actions_bleu2"].as_f64().unwrap() > 0.0, "{scores}");

    // The shipped int8 models give the PyTorch reference's tokens (the reference
    // runs on the same dequantized weights: weights-tools/golden demo).
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("demo/reference.json")).unwrap()).unwrap();
    assert_eq!(reference["num_beams"], 5, "the demo golden must use plan's default beams");
    assert_eq!(reference["max_new_tokens"], 30, "the demo golden must use plan's default length");
    let want = reference["clips"].as_array().unwrap();
    assert_eq!(want.len(), clips.len());
    for (got, want) in clips.iter().zip(want) {
        for key in ["actions_ids", "confirmation_ids"] {
            assert!(want[key].as_array().is_some_and(|a| !a.is_empty()), "golden clip {} has no {key}", want["clip"]);
            assert_eq!(got[key], want[key], "clip {} {key}: engine vs reference", want["clip"]);
        }
        assert_eq!(got["actions_text"], want["actions"]);
        assert_eq!(got["confirmation"], want["confirmation"]);
        assert!(got["seconds"].as_f64().is_some_and(|t| t > 0.0), "{got}");
    }

    // --task actions: the same action tokens, no confirmation generated.
    let out = avblip(&["plan", "--demo", "--json", "--task", "actions"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let only: Vec<_> = self::lines(&out).into_iter().filter(|l| l.get("clip").is_some()).collect();
    assert_eq!(only.len(), want.len());
    for (got, want) in only.iter().zip(want) {
        assert_eq!(got["actions_ids"], want["actions_ids"]);
        assert!(got.get("confirmation").is_none() && got.get("confirmation_ids").is_none(), "{got}");
    }
}
