//! `avblip quantize`: convert a model directory's weight matrices to a packed
//! format (int8, int4, f16, bf16) in Rust, so deployment needs no Python.
//!
//! Output: the same directory layout with one `model.safetensors` in which
//! every quantized matrix `{name}` holds the packed data (`I8`, `U8` for int4
//! nibbles, `F16`/`BF16`), `{name}_scales` its scales, and `__metadata__`
//! records `quant:{name}` = scheme for each, plus `avblip_quant` (the
//! requested scheme) and `avblip_quant_version`. Loading is an mmap: the
//! kernels read the packed bytes in place.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use avblip_loader::{Checkpoint, Dtype};
use avblip_model::nn::{QUANT_KEY, SCALES_SUFFIX};
use avblip_tensor::quant::{QMatrix, QuantScheme};
use clap::Args;
use safetensors::tensor::TensorView;

#[derive(Args)]
pub struct QuantizeArgs {
    /// Source model directory (OPT, BLIP-2 or AVBLIP; save_pretrained layout).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Target format: int8 (per output channel), int8-gG, int4-gG (G a multiple of 32), int4, f16, bf16.
    #[arg(long, value_name = "SCHEME")]
    pub to: String,
    /// Output directory (created; must not exist or be empty).
    #[arg(long, value_name = "DIR2")]
    pub out: PathBuf,
}

/// Matrices that are only looked up by row (never multiplied) stay f32.
fn quantizable(name: &str, shape: &[usize]) -> bool {
    shape.len() == 2
        && name.ends_with(".weight")
        && !name.starts_with("vision_model.")
        && !["embed_positions.weight", "context_offset_embeddings.weight", "segment_embeddings.weight"]
            .iter()
            .any(|s| name.ends_with(s))
}

fn dtype_of(s: &str) -> Dtype {
    match s {
        "F32" => Dtype::F32,
        "F16" => Dtype::F16,
        "BF16" => Dtype::BF16,
        "I8" => Dtype::I8,
        _ => Dtype::U8,
    }
}

/// A tensor ready to serialize: name, dtype, shape, little-endian bytes.
pub type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

/// Packs `w[n, k]` as `scheme` into the tensors stored for it (`{name}` data and,
/// for int schemes, `{name}_scales`), and records its `quant:{name}` metadata.
pub fn pack(
    name: &str,
    w: &[f32],
    n: usize,
    k: usize,
    scheme: QuantScheme,
    meta: &mut HashMap<String, String>,
) -> Result<Vec<RawTensor>> {
    let q =
        QMatrix::quantize(w, n, k, scheme).with_context(|| format!("quantizing `{name}` [{n}, {k}] to {scheme}"))?;
    let elem = |dt: &str| match dt {
        "F32" => 4,
        "F16" | "BF16" => 2,
        _ => 1,
    };
    let data = q.data_bytes();
    let cols = data.len() / n.max(1) / elem(scheme.data_dtype());
    let mut out = vec![(name.to_string(), dtype_of(scheme.data_dtype()), vec![n, cols], data)];
    if let Some(sd) = scheme.scale_dtype() {
        let scales = q.scale_bytes();
        let per_row = scales.len() / n.max(1) / elem(sd);
        out.push((format!("{name}{SCALES_SUFFIX}"), dtype_of(sd), vec![n, per_row], scales));
    }
    meta.insert(format!("{QUANT_KEY}{name}"), scheme.name());
    Ok(out)
}

pub fn run(a: &QuantizeArgs) -> Result<()> {
    let scheme = QuantScheme::parse(&a.to)?;
    if a.out.exists() && std::fs::read_dir(&a.out)?.next().is_some() {
        bail!("output directory {} exists and is not empty", a.out.display());
    }
    let ck = Checkpoint::open(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // Everything but the weights travels unchanged (configs, tokenizer files).
    for entry in std::fs::read_dir(&a.model)? {
        let p = entry?.path();
        let fname = p.file_name().unwrap_or_default().to_string_lossy().to_string();
        if p.is_file() && !fname.ends_with(".safetensors") && fname != "model.safetensors.index.json" {
            std::fs::copy(&p, a.out.join(&fname)).with_context(|| format!("copying {}", p.display()))?;
        }
    }
    let mut names: Vec<&str> = ck.names().collect();
    names.sort();
    let mut owned: Vec<RawTensor> = Vec::new();
    let mut meta: HashMap<String, String> = HashMap::new();
    let (mut before, mut after, mut packed, mut fallback) = (0usize, 0usize, 0usize, 0usize);
    for name in names {
        let (raw, dtype, shape) = ck.raw(name)?;
        before += raw.len();
        if !(quantizable(name, &shape) && matches!(dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16)) {
            after += raw.len();
            owned.push((name.to_string(), dtype, shape, raw.as_slice().to_vec()));
            continue;
        }
        let (n, k) = (shape[0], shape[1]);
        let w = ck.f32(name, &shape)?;
        // A group that does not divide k falls back to per-channel int8 (any k).
        let s = if scheme.validate(k).is_ok() {
            scheme
        } else {
            fallback += 1;
            QuantScheme::Int8 { group: 0 }
        };
        for t in pack(name, w.as_slice(), n, k, s, &mut meta)? {
            after += t.3.len();
            owned.push(t);
        }
        packed += 1;
    }
    meta.insert("avblip_quant".into(), scheme.name());
    meta.insert("avblip_quant_version".into(), "1".into());
    meta.insert("format".into(), "pt".into());
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b).with_context(|| format!("tensor {n}"))?)))
        .collect::<Result<_>>()?;
    let out_file = a.out.join("model.safetensors");
    safetensors::serialize_to_file(views, Some(meta), &out_file)
        .with_context(|| format!("writing {}", out_file.display()))?;
    eprintln!(
        "quantized {packed} matrices to {scheme}{}: {:.1} MB -> {:.1} MB, written to {}",
        if fallback > 0 {
            format!(" ({fallback} with k not divisible by the group kept as int8 per-channel)")
        } else {
            String::new()
        },
        before as f64 / 1e6,
        after as f64 / 1e6,
        out_file.display()
    );
    Ok(())
}
