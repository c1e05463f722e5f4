//! Accuracy of each weight format against f32, on the fixture prompts: top-1
//! agreement of the next-token distribution at every prefix position, and the
//! largest |Δlogit| relative to the largest |logit|. Printed, and checked with
//! a tolerance per format, for the prefill path (all positions at once) and
//! the decode path (one position per step: the GEMV kernels, for int8 the
//! fixed-point VNNI kernel where the CPU has it).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use avblip_model::OptModel;
use avblip_model::generate::Prefix;
use avblip_tensor::ThreadPool;
use common::{Golden, fixture};

fn quantize(model: &Path, to: &str) -> PathBuf {
    let out = std::env::temp_dir().join(format!(
        "avblip-quant-{}-{}-{to}",
        std::process::id(),
        model.file_name().unwrap().to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&out);
    let st = Command::new(env!("CARGO_BIN_EXE_avblip"))
        .args(["quantize", "--model", model.to_str().unwrap(), "--to", to, "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(st.status.success(), "quantize failed: {}", String::from_utf8_lossy(&st.stderr));
    out
}

/// All-position logits for every fixture prompt, from the prefill path (all
/// positions in one forward) or, with `decode`, the decode path (one position
/// per forward on a growing cache: the GEMV kernels).
fn logits(model: &OptModel, prompts: &[Vec<u32>], decode: bool) -> Vec<Vec<f32>> {
    let pool = ThreadPool::new(2).unwrap();
    pool.install(|| {
        prompts
            .iter()
            .map(|ids| {
                let p = Prefix::from_ids(model, ids).unwrap();
                let mut cache = model.new_cache(1, ids.len());
                if !decode {
                    return model.forward(&p.embeds, 1, ids.len(), &mut cache, true, None).unwrap();
                }
                let d = p.embeds.len() / ids.len();
                p.embeds.chunks_exact(d).flat_map(|e| model.forward(e, 1, 1, &mut cache, true, None).unwrap()).collect()
            })
            .collect()
    })
}

fn argmax(x: &[f32]) -> usize {
    (0..x.len()).fold(0, |b, i| if x[i] > x[b] { i } else { b })
}

#[test]
fn each_format_stays_close_to_f32() {
    // (format, minimum top-1 agreement, maximum |Δlogit| / max |logit|)
    // These tiny checkpoints are deliberately sharp (weights scaled ×2.5 so
    // greedy margins are clear), which makes them far more sensitive to weight
    // rounding than trained models: the bounds are per format and loose, and
    // guard against regressions (a broken kernel or layout drops agreement
    // to chance, ~0).
    let formats =
        [("f16", 1.0, 2e-3), ("bf16", 0.9, 0.06), ("int8", 0.85, 0.1), ("int8-g16", 0.8, 0.12), ("int4-g32", 0.3, 0.6)];
    for name in ["tiny-preln", "tiny-postln"] {
        let dir = fixture(&format!("opt/{name}"));
        let g = Golden::open(&format!("opt/{name}.golden.safetensors"));
        let prompts: Vec<Vec<u32>> =
            (0..g.usizes("prompts.count")[0]).map(|i| g.ids(&format!("p{i}.input_ids"))).collect();
        let (base, _) = OptModel::from_dir(&dir).unwrap();
        let want = logits(&base, &prompts, false);
        let v = base.vocab_size();
        for (fmt, min_agree, max_rel) in formats {
            let qdir = quantize(&dir, fmt);
            let (q, _) = OptModel::from_dir(&qdir).unwrap();
            assert_eq!(q.scheme().name(), fmt, "{name}: fc1 should be stored as {fmt}");
            for (path, got) in [("prefill", logits(&q, &prompts, false)), ("decode", logits(&q, &prompts, true))] {
                let (mut agree, mut total, mut max_d, mut max_abs) = (0, 0, 0.0f32, 0.0f32);
                for (a, b) in got.iter().zip(&want) {
                    assert_eq!(a.len(), b.len(), "{name} {fmt} {path}: logits");
                    for (ra, rb) in a.chunks_exact(v).zip(b.chunks_exact(v)) {
                        agree += usize::from(argmax(ra) == argmax(rb));
                        total += 1;
                        for (x, y) in ra.iter().zip(rb) {
                            max_d = max_d.max((x - y).abs());
                            max_abs = max_abs.max(y.abs());
                        }
                    }
                }
                let rate = agree as f64 / total as f64;
                let rel = max_d / max_abs;
                println!(
                    "{name} {fmt} {path}: top-1 agreement {agree}/{total} = {rate:.3}, max |Δlogit| {max_d:.4} ({rel:.2e} of max |logit| {max_abs:.1})"
                );
                assert!(rate >= min_agree, "{name} {fmt} {path}: top-1 agreement {rate:.3} < {min_agree}");
                assert!(rel <= max_rel, "{name} {fmt} {path}: relative max |Δlogit| {rel:.2e} > {max_rel:e}");
            }
            let _ = std::fs::remove_dir_all(&qdir);
        }
    }
}
