//! The long-context fusion encoder: a stack of
//! `torch.nn.TransformerEncoderLayer(batch_first=True)` blocks over the
//! `[current 32 ; context 32]` query tokens (docs/avblip-format.md).
//!
//! ```text
//! post-LN: x = norm1(x + SA(x));  x = norm2(x + linear2(act(linear1(x))))
//! pre-LN:  x = x + SA(norm1(x));  x = x + linear2(act(linear1(norm2(x))))
//! ```

use avblip_loader::{LoadError, VarBuilder};
use avblip_tensor::attention::{AttnDims, Mask, attention};
use avblip_tensor::{Buffer, ops};
use serde::Deserialize;

use crate::nn::{LayerNorm, Linear, Weight};

/// The `context.fusion` block of an AVBLIP config.
#[derive(Clone, Debug, Deserialize)]
pub struct FusionConfig {
    /// Encoder layers (the paper: 2).
    #[serde(default = "d_layers")]
    pub num_layers: usize,
    /// Heads.
    pub num_heads: usize,
    /// `dim_feedforward`.
    #[serde(default = "d_ffn")]
    pub ffn_dim: usize,
    /// `"relu"` (PyTorch's default) or `"gelu"` (erf).
    #[serde(default = "d_act")]
    pub activation: String,
    /// LayerNorm epsilon.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// Pre-LN when true.
    #[serde(default)]
    pub norm_first: bool,
}

fn d_layers() -> usize {
    2
}
fn d_ffn() -> usize {
    2048
}
fn d_act() -> String {
    "relu".into()
}
fn d_eps() -> f64 {
    1e-5
}

#[derive(Debug)]
struct EncoderLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    out_proj: Linear,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

/// Splits PyTorch's stacked `in_proj_weight` `[3d, d]` / `in_proj_bias` `[3d]`.
fn split_in_proj(vb: &VarBuilder<'_>, d: usize) -> Result<[Linear; 3], LoadError> {
    let w = vb.get("in_proj_weight", &[3 * d, d])?;
    let b = vb.get("in_proj_bias", &[3 * d])?;
    let part = |i: usize| Linear {
        weight: Weight::F32(Buffer::owned(w.as_slice()[i * d * d..(i + 1) * d * d].to_vec())),
        bias: Some(Buffer::owned(b.as_slice()[i * d..(i + 1) * d].to_vec())),
        n_out: d,
        n_in: d,
    };
    Ok([part(0), part(1), part(2)])
}

/// The fusion encoder.
#[derive(Debug)]
pub struct Fusion {
    /// The configuration.
    pub config: FusionConfig,
    segment_embeddings: Buffer,
    layers: Vec<EncoderLayer>,
    d: usize,
}

impl Fusion {
    /// Loads `{vb}.segment_embeddings.weight` and `{vb}.layers.{i}.*` for width `d`.
    pub fn load(config: FusionConfig, vb: &VarBuilder<'_>, d: usize) -> Result<Self, LoadError> {
        let eps = config.layer_norm_eps as f32;
        let mut layers = Vec::new();
        for i in 0..config.num_layers {
            let l = vb.pp("layers").pp(i);
            let [q, k, v] = split_in_proj(&l.pp("self_attn"), d)?;
            layers.push(EncoderLayer {
                q,
                k,
                v,
                out_proj: Linear::load(&l.pp("self_attn").pp("out_proj"), d, d, true)?,
                linear1: Linear::load(&l.pp("linear1"), d, config.ffn_dim, true)?,
                linear2: Linear::load(&l.pp("linear2"), config.ffn_dim, d, true)?,
                norm1: LayerNorm::load(&l.pp("norm1"), d, eps, true)?,
                norm2: LayerNorm::load(&l.pp("norm2"), d, eps, true)?,
            });
        }
        let segment_embeddings = vb.pp("segment_embeddings").get("weight", &[2, d])?;
        Ok(Fusion { config, segment_embeddings, layers, d })
    }

    /// Checks the config; `path` names the file in errors.
    pub fn validate(config: &FusionConfig, d: usize, path: &std::path::Path) -> Result<(), LoadError> {
        if config.num_heads == 0 || !d.is_multiple_of(config.num_heads) {
            return Err(LoadError::config(
                path,
                format!("context.fusion.num_heads {} does not divide width {d}", config.num_heads),
            ));
        }
        if config.activation != "relu" && config.activation != "gelu" {
            return Err(LoadError::config(
                path,
                format!("context.fusion.activation \"{}\" (expected relu or gelu)", config.activation),
            ));
        }
        Ok(())
    }

    /// `current`, `context`: `[n, d]` each → fused `[2n, d]`.
    pub fn forward(&self, current: &[f32], context: &[f32], n: usize) -> Vec<f32> {
        let d = self.d;
        let seg = self.segment_embeddings.as_slice();
        let mut x = Vec::with_capacity(2 * n * d);
        for (part, s) in [(current, 0), (context, 1)] {
            for r in 0..n {
                x.extend(part[r * d..(r + 1) * d].iter().zip(&seg[s * d..(s + 1) * d]).map(|(a, b)| a + b));
            }
        }
        let l = 2 * n;
        for layer in &self.layers {
            let sa = |inp: &[f32]| {
                let heads = self.config.num_heads;
                let (q, k, v) = (layer.q.forward(inp, l), layer.k.forward(inp, l), layer.v.forward(inp, l));
                let mut ctx = vec![0.0; l * d];
                let dims = AttnDims { lq: l, lk: l, heads, head_dim: d / heads };
                attention(&q, &k, &v, dims, ((d / heads) as f32).powf(-0.5), Mask::default(), &mut ctx);
                layer.out_proj.forward(&ctx, l)
            };
            let ff = |inp: &[f32]| {
                let mut hmid = layer.linear1.forward(inp, l);
                if self.config.activation == "gelu" {
                    ops::gelu(&mut hmid);
                } else {
                    ops::relu(&mut hmid);
                }
                layer.linear2.forward(&hmid, l)
            };
            if self.config.norm_first {
                let mut t = x.clone();
                layer.norm1.forward(&mut t);
                ops::add_inplace(&mut x, &sa(&t));
                let mut t = x.clone();
                layer.norm2.forward(&mut t);
                ops::add_inplace(&mut x, &ff(&t));
            } else {
                let a = sa(&x);
                ops::add_inplace(&mut x, &a);
                layer.norm1.forward(&mut x);
                let f = ff(&x);
                ops::add_inplace(&mut x, &f);
                layer.norm2.forward(&mut x);
            }
        }
        x
    }
}
