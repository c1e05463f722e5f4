//! BLIP-2 mode against transformers (`Blip2ForConditionalGeneration`,
//! 4.x and 5.x directory layouts): Q-former output and projection within
//! 1e-4 and identical greedy and beam tokens, for feature lengths 1 to 40,
//! with and without a prompt — through the library and through the CLI.

mod common;

use std::process::Command;

use avblip_loader::SafetensorsFile;
use avblip_model::blip2::Blip2Model;
use avblip_model::generate::{GenerationConfig, generate};
use avblip_tensor::ThreadPool;
use common::{Golden, assert_close, fixture};

const LENGTHS: &[usize] = &[1, 2, 5, 17, 33, 40];

fn features(s: usize) -> Vec<f32> {
    let f = SafetensorsFile::open(&fixture(&format!("blip2/features/s{s}.safetensors"))).unwrap();
    f.f32("image_embeds").unwrap().unwrap().as_slice().to_vec()
}

#[test]
fn qformer_projection_and_tokens_match_hf() {
    let g = Golden::open("blip2/tiny-blip2.golden.safetensors");
    let pool = ThreadPool::new(2).unwrap();
    for layout in ["tiny-blip2-v5", "tiny-blip2-v4"] {
        let model =
            Blip2Model::from_dir(&fixture(&format!("blip2/{layout}"))).unwrap_or_else(|e| panic!("{layout}: {e}"));
        let eos = vec![50118];
        for &s in LENGTHS {
            let feats = features(s);
            for prompt in ["none", "photo"] {
                let base = format!("s{s}.{prompt}");
                let mut ids = vec![model.opt.config.bos_token_id];
                ids.extend(g.ids(&format!("{base}.prompt_ids")));
                let (prefix, st) = model.prefix(&feats, s, &ids).unwrap();
                assert_close(
                    &st.qformer_out,
                    &g.f32(&format!("{base}.qformer_out")),
                    1e-4,
                    1e-4,
                    &format!("{layout} {base} qformer"),
                );
                assert_close(
                    &st.projected,
                    &g.f32(&format!("{base}.projected")),
                    1e-4,
                    1e-4,
                    &format!("{layout} {base} projected"),
                );
                for (variant, max_new, beams) in [("greedy", 10, 1), ("beam4", 8, 4)] {
                    let cfg = GenerationConfig {
                        max_new_tokens: max_new,
                        num_beams: beams,
                        eos_token_ids: eos.clone(),
                        ..Default::default()
                    };
                    let got = pool.install(|| generate(&model.opt, &prefix, &cfg, false)).unwrap().ids;
                    assert_eq!(got, g.ids(&format!("{base}.{variant}.ids")), "{layout} {base} {variant}");
                }
            }
        }
    }
}

#[test]
fn cli_generate_with_features_matches_hf() {
    let g = Golden::open("blip2/tiny-blip2.golden.safetensors");
    let model = fixture("blip2/tiny-blip2-v5");
    for s in [1, 33] {
        let feats = fixture(&format!("blip2/features/s{s}.safetensors"));
        let out = Command::new(env!("CARGO_BIN_EXE_avblip"))
            .args(["generate", "--model", model.to_str().unwrap(), "--features", feats.to_str().unwrap()])
            .args(["--prompt", "a photo of", "--max-new-tokens", "8", "--num-beams", "4", "--json"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let ids: Vec<u32> = v["ids"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        assert_eq!(ids, g.ids(&format!("s{s}.photo.beam4.ids")), "s{s}");
    }
    // A features file of the wrong width is an error naming the tensor and the width.
    let out = Command::new(env!("CARGO_BIN_EXE_avblip"))
        .args(["generate", "--model", model.to_str().unwrap(), "--features"])
        .arg(fixture("avblip/videos/v1.safetensors"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("image_embeds"), "{msg}");
}
