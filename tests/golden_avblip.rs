//! The AVBLIP planner model against the PyTorch reference
//! (`weights-tools/avblip_tools/avblip_ref.py`, built on transformers'
//! `Blip2QFormerModel` and `OPTForCausalLM`): identical tokens for every
//! context spec, text setting, task and clip of 1-, 2- and 7-clip videos, and
//! per-stage activations within 1e-4.

mod common;

use std::collections::BTreeMap;

use avblip_model::avblip::{AvblipModel, Task, TextSource};
use avblip_model::context::ContextSpec;
use avblip_model::features::{Sidecar, VideoFeatures};
use avblip_model::generate::{GenerationConfig, generate};
use avblip_tensor::ThreadPool;
use common::{Golden, assert_close, fixture};

const MODELS: &[&str] = &["avblip-ctx-text", "avblip-base", "avblip-multitask"];

fn sources(key: &str) -> Vec<TextSource> {
    match key {
        "none" => vec![],
        "sub" => vec![TextSource::Subtitle],
        "subdesc" => vec![TextSource::Subtitle, TextSource::Description],
        other => panic!("unknown text key {other}"),
    }
}

fn task(name: &str) -> Task {
    match name {
        "actions" => Task::Actions,
        "confirmation" => Task::Confirmation,
        other => panic!("unknown task {other}"),
    }
}

struct Case {
    video: String,
    clip: usize,
    spec: ContextSpec,
    text: String,
    task: String,
}

/// Every `{video}.c{clip}.{spec}.{text}.{task}` run in a golden file.
fn cases(g: &Golden) -> Vec<(String, Case)> {
    let specs: BTreeMap<String, String> = serde_json::from_str(&g.file.metadata()["spec_keys"]).unwrap();
    let by_key: BTreeMap<&str, &str> = specs.iter().map(|(s, k)| (k.as_str(), s.as_str())).collect();
    let mut out: Vec<(String, Case)> = g
        .file
        .names()
        .filter_map(|n| n.strip_suffix(".greedy.ids"))
        .map(|base| {
            let parts: Vec<&str> = base.split('.').collect();
            let spec_text = by_key.get(parts[2]).copied().unwrap_or(parts[2]);
            let case = Case {
                video: parts[0].to_string(),
                clip: parts[1].trim_start_matches('c').parse().unwrap(),
                spec: ContextSpec::parse(spec_text).unwrap(),
                text: parts[3].to_string(),
                task: parts[4].to_string(),
            };
            assert_eq!(case.spec.key(), parts[2], "spec key convention");
            (base.to_string(), case)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn videos(model: &AvblipModel) -> BTreeMap<String, (VideoFeatures, Sidecar)> {
    ["v1", "v2", "v7"]
        .iter()
        .map(|v| {
            let f = VideoFeatures::open(&fixture(&format!("avblip/videos/{v}.safetensors")), &model.config.modalities)
                .unwrap();
            let s = Sidecar::open(&fixture(&format!("avblip/videos/{v}.json"))).unwrap();
            (v.to_string(), (f, s))
        })
        .collect()
}

#[test]
fn tokens_match_the_pytorch_reference() {
    let pool = ThreadPool::new(2).unwrap();
    for name in MODELS {
        let model =
            AvblipModel::from_dir(&fixture(&format!("avblip/{name}"))).unwrap_or_else(|e| panic!("{name}: {e}"));
        let g = Golden::open(&format!("avblip/{name}.golden.safetensors"));
        let vids = videos(&model);
        let eos = model.opt.config.eos_ids();
        let mut checked = 0;
        let mut failures = Vec::new();
        for (base, c) in cases(&g) {
            let (video, sidecar) = &vids[&c.video];
            let (prefix, _, _) =
                model.prefix(video, Some(sidecar), c.clip, &c.spec, &sources(&c.text), task(&c.task)).unwrap();
            for (variant, max_new, beams) in [("greedy", 12, 1), ("beam4", 10, 4)] {
                let cfg = GenerationConfig {
                    max_new_tokens: max_new,
                    num_beams: beams,
                    eos_token_ids: eos.clone(),
                    ..Default::default()
                };
                let got = pool.install(|| generate(&model.opt, &prefix, &cfg, false)).unwrap().ids;
                let want = g.ids(&format!("{base}.{variant}.ids"));
                if got != want {
                    failures.push(format!("{base}.{variant}: got {got:?}, want {want:?}"));
                }
                checked += 1;
            }
        }
        assert!(failures.is_empty(), "{name}: {} of {checked} runs differ:\n{}", failures.len(), failures.join("\n"));
        assert!(checked >= 20, "{name}: only {checked} runs");
    }
}

#[test]
fn stages_match_the_pytorch_reference() {
    for name in MODELS {
        let model = AvblipModel::from_dir(&fixture(&format!("avblip/{name}"))).unwrap();
        let g = Golden::open(&format!("avblip/{name}.golden.safetensors"));
        let vids = videos(&model);
        let mut checked = 0;
        for (base, c) in cases(&g) {
            if !g.has(&format!("{base}.stage.E_cur")) {
                continue;
            }
            let (video, sidecar) = &vids[&c.video];
            let (prefix, st, _) =
                model.prefix(video, Some(sidecar), c.clip, &c.spec, &sources(&c.text), task(&c.task)).unwrap();
            let check = |stage: &str, got: &[f32]| {
                let key = format!("{base}.stage.{stage}");
                assert_close(got, &g.f32(&key), 1e-4, 1e-4, &key);
            };
            check("E_cur", &st.e_cur);
            check("qformer_out", &st.qformer_out);
            if g.has(&format!("{base}.stage.fusion_out")) {
                check("E_ctx", &st.e_ctx);
                check("context_qformer_out", &st.context_qformer_out);
                check("fusion_out", &st.fusion_out);
                let offsets: Vec<i64> = g.file.i64(&format!("{base}.context_offsets")).unwrap().unwrap();
                assert_eq!(
                    st.context_clips.iter().map(|&(_, o)| o).collect::<Vec<_>>(),
                    offsets,
                    "{base} context offsets"
                );
            }
            check("projected", &st.projected);
            check("prefix", &prefix.embeds);
            assert_eq!(st.text_ids, g.ids(&format!("{base}.text_ids")), "{base} text ids");
            checked += 1;
        }
        assert!(checked > 0, "{name}: no stage goldens");
    }
}
