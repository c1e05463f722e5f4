//! `avblip bench`: load time, prefill and decode throughput, effective weight
//! bandwidth and peak RSS of the OPT decoder, on a real model directory or on
//! random weights of a named OPT shape.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use avblip_loader::Dtype;
use avblip_model::OptModel;
use avblip_model::generate::{GenerationConfig, Prefix, generate};
use avblip_tensor::quant::{QuantScheme, selected_kernel};
use clap::Args;
use safetensors::tensor::TensorView;
use serde_json::json;

#[derive(Args)]
pub struct BenchArgs {
    /// opt-125m, opt-1.3b, opt-2.7b (random weights of that shape), or an OPT model directory.
    #[arg(long, value_name = "SHAPE|DIR")]
    pub shape: String,
    /// Weight format for random weights: f32, f16, bf16, int8, int8-gG, int4-gG.
    #[arg(long, default_value = "f32", value_name = "Q")]
    pub quant: String,
    /// Prompt length for the prefill measurement.
    #[arg(long, default_value_t = 64, value_name = "N")]
    pub prompt_tokens: usize,
    /// Tokens decoded for the decode measurement.
    #[arg(long, default_value_t = 32, value_name = "N")]
    pub new_tokens: usize,
    /// Beams for the decode measurement (1 = greedy).
    #[arg(long, default_value_t = 1, value_name = "K")]
    pub num_beams: usize,
    /// Where random checkpoints are written and reused (default: the system temp dir).
    #[arg(long, value_name = "DIR")]
    pub cache_dir: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Also compare the next-token logits at every position of fixed prompts with a reference:
    /// `f32` (the f32 twin of a named random shape) or an OPT model directory (e.g. the checkpoint a
    /// quantized directory was made from). Prints top-1 agreement and max |Δlogit| / max |logit|,
    /// for the prefill path (all positions at once) and the decode path (one position per step).
    #[arg(long, value_name = "f32|DIR")]
    pub accuracy_vs: Option<String>,
    /// With --accuracy-vs: the prompts, one per non-empty line of FILE (tokenized by the model
    /// directory's tokenizer, each cut to its first 64 tokens), instead of the 10 built-in
    /// sentences (about 200 positions, too few to resolve agreement finer than ±0.5 %).
    #[arg(long, value_name = "FILE", requires = "accuracy_vs")]
    pub accuracy_texts: Option<PathBuf>,
}

/// Fixed English prompts for `--accuracy-vs` when the model directory has a tokenizer (else
/// [`ACCURACY_PROMPTS`] prompts of token ids from the timing formula).
const ACCURACY_TEXTS: [&str; 10] = [
    "pick fish from pan, place fish on paper towel, wipe counter with cloth",
    "I will take the fish out of the pan and put it on the paper towel, then wipe the counter.",
    "Now I am going to pour the soy sauce into the bowl and stir the sauce with a spoon.",
    "open fridge, pick egg from fridge, close fridge, cut onion on cutting board, scoop rice into pot",
    "A person cuts the tomato with the knife. Then they place the knife on the counter.",
    "okay so now we add the butter to the pan and let it melt like that",
    "pick knife from counter, cut carrot with knife, place knife on counter, turn on stove",
    "Let me squeeze the lemon over the salad and then stir the salad in the bowl.",
    "The video shows a soup being prepared in a bright home kitchen with a large pot on the stove.",
    "turn off stove, pick pot from stove, pour soup into bowl, place pot on counter",
];
const ACCURACY_PROMPTS: usize = 4;
const ACCURACY_LEN: usize = 64;

/// Agreement of a model's next-token logits with a reference's over every position of the
/// accuracy prompts: top-1 agreement and max |Δlogit| / max |reference logit|.
struct Accuracy {
    positions: usize,
    /// The model's prefill path (all positions in one forward).
    prefill: (f64, f64),
    /// The model's decode path (one position per forward on a growing cache: the GEMV kernels).
    decode: (f64, f64),
}

/// [`Accuracy`] of `model` against `reference` (whose logits come from its prefill path).
fn accuracy(dir: &Path, texts: Option<&Path>, model: &OptModel, reference: &OptModel) -> Result<Accuracy> {
    let v = model.vocab_size();
    if reference.vocab_size() != v {
        bail!("--accuracy-vs: the reference has {} logits, the model {v}", reference.vocab_size());
    }
    let prompts: Vec<Vec<u32>> = match (texts, avblip_tokenizer::Tokenizer::from_dir(dir)) {
        (Some(file), Ok(tok)) => {
            let text = std::fs::read_to_string(file)
                .with_context(|| format!("--accuracy-texts: reading {}", file.display()))?;
            let prompts: Vec<Vec<u32>> = text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|l| tok.encode(l.trim()).into_iter().take(ACCURACY_LEN).collect())
                .collect();
            if prompts.is_empty() {
                bail!("--accuracy-texts: {} has no non-empty line", file.display());
            }
            prompts
        }
        (Some(_), Err(e)) => {
            return Err(e).with_context(|| format!("--accuracy-texts needs a tokenizer in {}", dir.display()));
        }
        (None, Ok(tok)) => ACCURACY_TEXTS.iter().map(|t| tok.encode(t)).collect(),
        (None, Err(_)) => (0..ACCURACY_PROMPTS)
            .map(|p| (0..ACCURACY_LEN).map(|i| 100 + ((p * ACCURACY_LEN + i) as u32 * 7919) % 40000).collect())
            .collect(),
    };
    // All-position logits from the prefill path (one forward) or, with `decode`, the decode path
    // (one position per forward on a growing cache: the GEMV kernels).
    let logits = |m: &OptModel, ids: &[u32], decode: bool| -> Result<Vec<f32>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let prefix = Prefix::from_ids(m, ids)?;
        let mut cache = m.new_cache(1, ids.len());
        if !decode {
            return Ok(m.forward(&prefix.embeds, 1, ids.len(), &mut cache, true, None)?);
        }
        let mut out = Vec::with_capacity(ids.len() * v);
        for e in prefix.embeds.chunks_exact(prefix.embeds.len() / ids.len()) {
            out.extend(m.forward(e, 1, 1, &mut cache, true, None)?);
        }
        Ok(out)
    };
    let argmax = |x: &[f32]| (0..x.len()).fold(0, |b, i| if x[i] > x[b] { i } else { b });
    // (agreeing positions, worst relative |Δlogit|) of `got` against `want`.
    let compare = |got: &[f32], want: &[f32]| {
        let (mut agree, mut worst) = (0usize, 0.0f64);
        for (g, w) in got.chunks_exact(v).zip(want.chunks_exact(v)) {
            agree += usize::from(argmax(g) == argmax(w));
            let scale = w.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(f32::MIN_POSITIVE);
            let d = g.iter().zip(w).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            worst = worst.max(f64::from(d / scale));
        }
        (agree, worst)
    };
    let (mut total, mut pre, mut dec) = (0usize, (0usize, 0.0f64), (0usize, 0.0f64));
    for ids in &prompts {
        let want = logits(reference, ids, false)?;
        total += want.len() / v;
        for (acc, got) in [(&mut pre, logits(model, ids, false)?), (&mut dec, logits(model, ids, true)?)] {
            let (a, w) = compare(&got, &want);
            *acc = (acc.0 + a, acc.1.max(w));
        }
    }
    let rate = |a: usize| a as f64 / total.max(1) as f64;
    Ok(Accuracy { positions: total, prefill: (rate(pre.0), pre.1), decode: (rate(dec.0), dec.1) })
}

/// (hidden, layers, heads, ffn) of the released OPT models (ARCH_SPEC §2.1).
fn shape_of(name: &str) -> Option<(usize, usize, usize, usize)> {
    Some(match name {
        "opt-125m" => (768, 12, 12, 3072),
        "opt-1.3b" => (2048, 24, 32, 8192),
        "opt-2.7b" => (2560, 32, 32, 10240),
        _ => return None,
    })
}

/// Deterministic N(0, σ²) samples (xorshift + Box–Muller); speed over quality.
struct Normal(u64);
impl Normal {
    fn uniform(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 + 0.5) / (1u64 << 24) as f32
    }
    fn fill(&mut self, out: &mut [f32], std: f32) {
        for pair in out.chunks_mut(2) {
            let (u, v) = (self.uniform(), self.uniform());
            let r = (-2.0 * u.ln()).sqrt() * std;
            let t = std::f32::consts::TAU * v;
            pair[0] = r * t.cos();
            if pair.len() > 1 {
                pair[1] = r * t.sin();
            }
        }
    }
}

/// Writes a random OPT checkpoint of `shape` in `scheme` (once; reused after).
fn random_checkpoint(name: &str, scheme: QuantScheme, cache: &Path) -> Result<PathBuf> {
    let (h, layers, heads, ffn) = shape_of(name).expect("checked");
    let dir = cache.join(format!("avblip-bench-{name}-{}", scheme.name()));
    if dir.join("model.safetensors").is_file() {
        return Ok(dir);
    }
    eprintln!("writing random {name} weights ({scheme}) to {} (once)", dir.display());
    std::fs::create_dir_all(&dir)?;
    let vocab = 50272;
    let config = json!({"model_type": "opt", "vocab_size": vocab, "hidden_size": h, "num_hidden_layers": layers,
        "num_attention_heads": heads, "ffn_dim": ffn, "max_position_embeddings": 2048, "do_layer_norm_before": true,
        "word_embed_proj_dim": h, "activation_function": "relu", "bos_token_id": 2, "eos_token_id": 2, "pad_token_id": 1});
    std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&config)?)?;
    let mut rng = Normal(0x5eed);
    let mut tensors: Vec<crate::quantize::RawTensor> = Vec::new();
    let mut meta = HashMap::new();
    let mut add = |name: String, shape: Vec<usize>, matrix: bool, rng: &mut Normal, fill: Option<f32>| -> Result<()> {
        let n: usize = shape.iter().product();
        let mut v = vec![0.0f32; n];
        match fill {
            Some(c) => v.fill(c),
            None => rng.fill(&mut v, 0.02),
        }
        if matrix && scheme != QuantScheme::F32 {
            tensors.extend(crate::quantize::pack(&name, &v, shape[0], shape[1], scheme, &mut meta)?);
        } else {
            tensors.push((name, Dtype::F32, shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()));
        }
        Ok(())
    };
    let p = "model.decoder";
    add(format!("{p}.embed_tokens.weight"), vec![vocab, h], true, &mut rng, None)?;
    add(format!("{p}.embed_positions.weight"), vec![2050, h], false, &mut rng, None)?;
    add(format!("{p}.final_layer_norm.weight"), vec![h], false, &mut rng, Some(1.0))?;
    add(format!("{p}.final_layer_norm.bias"), vec![h], false, &mut rng, Some(0.0))?;
    for l in 0..layers {
        let lp = format!("{p}.layers.{l}");
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(format!("{lp}.self_attn.{proj}.weight"), vec![h, h], true, &mut rng, None)?;
            add(format!("{lp}.self_attn.{proj}.bias"), vec![h], false, &mut rng, Some(0.0))?;
        }
        add(format!("{lp}.fc1.weight"), vec![ffn, h], true, &mut rng, None)?;
        add(format!("{lp}.fc1.bias"), vec![ffn], false, &mut rng, Some(0.0))?;
        add(format!("{lp}.fc2.weight"), vec![h, ffn], true, &mut rng, None)?;
        add(format!("{lp}.fc2.bias"), vec![h], false, &mut rng, Some(0.0))?;
        for ln in ["self_attn_layer_norm", "final_layer_norm"] {
            add(format!("{lp}.{ln}.weight"), vec![h], false, &mut rng, Some(1.0))?;
            add(format!("{lp}.{ln}.bias"), vec![h], false, &mut rng, Some(0.0))?;
        }
    }
    meta.insert("avblip_quant".into(), scheme.name());
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b)?)))
        .collect::<Result<_>>()?;
    safetensors::serialize_to_file(views, Some(meta), &dir.join("model.safetensors"))?;
    Ok(dir)
}

/// Peak resident set size (VmHWM) in bytes, Linux only.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kb| kb * 1024)
}

pub fn run(a: &BenchArgs) -> Result<()> {
    let scheme = QuantScheme::parse(&a.quant)?;
    let dir = if shape_of(&a.shape).is_some() {
        let cache = a.cache_dir.clone().unwrap_or_else(std::env::temp_dir);
        random_checkpoint(&a.shape, scheme, &cache)?
    } else {
        let d = PathBuf::from(&a.shape);
        if !d.is_dir() {
            bail!("--shape {}: neither opt-125m/opt-1.3b/opt-2.7b nor a model directory", a.shape);
        }
        d
    };
    // Load = open + mmap + one 1-token forward: the mmap is lazy, so without the
    // warm-up forward the page faults of first touch would be billed to prefill.
    let t0 = Instant::now();
    let (model, _ck) = OptModel::from_dir(&dir).with_context(|| format!("loading {}", dir.display()))?;
    let mmap_s = t0.elapsed().as_secs_f64();
    {
        let warm = Prefix::from_ids(&model, &[2])?;
        let mut c = model.new_cache(1, 1);
        model.forward(&warm.embeds, 1, 1, &mut c, false, None)?;
    }
    let load_s = t0.elapsed().as_secs_f64();
    let ids: Vec<u32> = (0..a.prompt_tokens.max(1)).map(|i| 100 + (i as u32 * 7919) % 40000).collect();
    // Prefill: one forward over the prompt.
    let prefix = Prefix::from_ids(&model, &ids)?;
    let t1 = Instant::now();
    let mut cache = model.new_cache(1, ids.len());
    model.forward(&prefix.embeds, 1, ids.len(), &mut cache, false, None)?;
    let prefill_s = t1.elapsed().as_secs_f64();
    // Decode: generate (no EOS) from a one-token prompt, minus the one-token prefill.
    let cfg = GenerationConfig {
        max_new_tokens: a.new_tokens,
        num_beams: a.num_beams,
        eos_token_ids: vec![],
        ..Default::default()
    };
    let one = Prefix::from_ids(&model, &ids[..1])?;
    let t2 = Instant::now();
    let out = generate(&model, &one, &cfg, false)?;
    let decode_s = t2.elapsed().as_secs_f64();
    let steps = out.ids.len().max(1);
    let decode_tok_s = steps as f64 / decode_s;
    let bytes = model.decode_weight_bytes() as f64;
    let scheme = model.scheme();
    // The kernels that ran: decode (the GEMV for one row per beam) and prefill
    // can differ (the amx kernel's GEMV is the AVX-512 one; int8 decode on VNNI
    // is fixed point; int4-g32 is fixed point for one row only).
    let (decode_kernel, prefill_kernel) = if scheme == QuantScheme::F32 {
        // f32 weights run `matmul::linear`: faer, or the kernel's own GEMM
        // for prompts where it has one.
        let hidden = model.config.hidden_size;
        let prefill = if avblip_tensor::matmul::linear_on_quant_kernel(ids.len(), hidden) {
            selected_kernel()?.matmul_name(scheme, ids.len(), hidden)
        } else {
            "faer-f32"
        };
        ("faer-f32".to_string(), prefill.to_string())
    } else {
        let k = selected_kernel()?;
        let hidden = model.config.hidden_size;
        (k.gemv_name(scheme, a.num_beams, hidden).to_string(), k.matmul_name(scheme, ids.len(), hidden).to_string())
    };
    let kernel = if decode_kernel == prefill_kernel {
        decode_kernel.clone()
    } else {
        format!("{decode_kernel} (decode), {prefill_kernel} (prefill)")
    };
    let acc = match a.accuracy_vs.as_deref() {
        None => None,
        Some(r) => {
            let rdir = if r == "f32" {
                if shape_of(&a.shape).is_none() {
                    bail!("--accuracy-vs f32 needs a named --shape; for a directory give the reference directory");
                }
                let cache = a.cache_dir.clone().unwrap_or_else(std::env::temp_dir);
                random_checkpoint(&a.shape, QuantScheme::F32, &cache)?
            } else {
                PathBuf::from(r)
            };
            let (reference, _rck) =
                OptModel::from_dir(&rdir).with_context(|| format!("loading the reference {}", rdir.display()))?;
            Some((rdir.display().to_string(), accuracy(&dir, a.accuracy_texts.as_deref(), &model, &reference)?))
        }
    };
    let mut report = json!({
        "shape": a.shape, "quant": scheme.name(), "kernel": kernel, "decode_kernel": decode_kernel,
        "prefill_kernel": prefill_kernel, "threads": rayon::current_num_threads(),
        "load_s": load_s, "mmap_s": mmap_s, "prefill_tokens": ids.len(), "prefill_s": prefill_s, "prefill_tok_s": ids.len() as f64 / prefill_s,
        "decode_tokens": steps, "num_beams": a.num_beams, "decode_s": decode_s, "decode_tok_s": decode_tok_s,
        "weight_bytes_per_token": bytes, "decode_gb_s": bytes * decode_tok_s / 1e9,
        "peak_rss_bytes": peak_rss(),
    });
    if let Some((rdir, acc)) = &acc {
        let texts = a.accuracy_texts.as_ref().map(|p| p.display().to_string());
        report["accuracy"] = json!({"reference": rdir, "texts": texts, "positions": acc.positions,
            "top1_agreement": acc.prefill.0, "max_dlogit_rel": acc.prefill.1,
            "decode_top1_agreement": acc.decode.0, "decode_max_dlogit_rel": acc.decode.1});
    }
    if a.json {
        println!("{report}");
    } else {
        println!(
            "{} {} [{kernel}, {} threads]: load {load_s:.2} s, prefill {} tok in {prefill_s:.3} s ({:.1} tok/s), decode {:.2} tok/s ({:.1} GB/s of weights), peak RSS {:.2} GiB",
            a.shape,
            scheme,
            rayon::current_num_threads(),
            ids.len(),
            ids.len() as f64 / prefill_s,
            decode_tok_s,
            bytes * decode_tok_s / 1e9,
            peak_rss().unwrap_or(0) as f64 / (1u64 << 30) as f64
        );
        if let Some((rdir, acc)) = &acc {
            println!(
                "accuracy vs {rdir} over {} positions: prefill top-1 agreement {:.2} %, max |Δlogit| / max |logit| {:.2e}; decode {:.2} %, {:.2e}",
                acc.positions,
                100.0 * acc.prefill.0,
                acc.prefill.1,
                100.0 * acc.decode.0,
                acc.decode.1
            );
        }
    }
    Ok(())
}
