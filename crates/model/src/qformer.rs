//! BLIP-2 Q-former, as Hugging Face `Blip2QFormerModel` on the query-only path
//! (`transformers/models/blip_2/modeling_blip_2.py`; ARCH_SPEC §1.3–1.6).
//!
//! ```text
//! X = LayerNorm(query_tokens)                       // no position embedding on queries
//! for layer i:
//!     X = LN(X + SelfAttn(X))                         // attention.{attention,output}
//!     if i % cross_attention_frequency == 0:
//!         X = LN(X + CrossAttn(X, E))                 // crossattention.*, K/V from the encoder
//!     X = LN(X + W2·gelu(W1·X))                       // intermediate_query / output_query
//! ```
//! Post-LN (BERT style), eps from the config (1e-12), exact-erf GELU, scores
//! scaled by `head_dim^-0.5`. Inputs are unpadded (one clip at a time), so the
//! self and encoder masks are all ones and contribute nothing.

use avblip_loader::{LoadError, VarBuilder};
use avblip_tensor::attention::{AttnDims, Mask, attention};
use avblip_tensor::ops;
use serde::Deserialize;

use crate::nn::{LayerNorm, Linear};

/// `Blip2QFormerConfig` (HF names and defaults).
#[derive(Clone, Debug, Deserialize)]
pub struct QFormerConfig {
    /// Width of the queries.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// Layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Heads.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// FFN width.
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    /// `"gelu"` (erf) is what BLIP-2 uses.
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// LayerNorm epsilon.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// Cross-attention in layers `i % f == 0`.
    #[serde(default = "d_freq")]
    pub cross_attention_frequency: usize,
    /// Width of the encoder features cross-attention reads.
    #[serde(default = "d_enc")]
    pub encoder_hidden_size: usize,
}

fn d_hidden() -> usize {
    768
}
fn d_layers() -> usize {
    12
}
fn d_heads() -> usize {
    12
}
fn d_inter() -> usize {
    3072
}
fn d_act() -> String {
    "gelu".into()
}
fn d_eps() -> f64 {
    1e-12
}
fn d_freq() -> usize {
    2
}
fn d_enc() -> usize {
    1408
}

impl QFormerConfig {
    /// Checks what the forward pass relies on; `what` names the config in errors.
    pub fn validate(&self, path: &std::path::Path, what: &str) -> Result<(), LoadError> {
        let bad = |m: String| Err(LoadError::config(path, format!("{what}: {m}")));
        if self.num_attention_heads == 0 || !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return bad(format!(
                "hidden_size {} not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.hidden_act != "gelu" {
            return bad(format!("hidden_act \"{}\" is not supported (BLIP-2 uses \"gelu\")", self.hidden_act));
        }
        if self.cross_attention_frequency == 0 {
            return bad("cross_attention_frequency must be at least 1".into());
        }
        Ok(())
    }
}

/// Multi-head attention + `output.dense` + residual LayerNorm (one
/// `Blip2QFormerAttention`).
#[derive(Debug)]
struct AttnBlock {
    query: Linear,
    key: Linear,
    value: Linear,
    dense: Linear,
    norm: LayerNorm,
}

impl AttnBlock {
    fn load(vb: &VarBuilder<'_>, h: usize, kv_in: usize, eps: f32) -> Result<Self, LoadError> {
        let a = vb.pp("attention");
        let o = vb.pp("output");
        Ok(AttnBlock {
            query: Linear::load(&a.pp("query"), h, h, true)?,
            key: Linear::load(&a.pp("key"), kv_in, h, true)?,
            value: Linear::load(&a.pp("value"), kv_in, h, true)?,
            dense: Linear::load(&o.pp("dense"), h, h, true)?,
            norm: LayerNorm::load(&o.pp("LayerNorm"), h, eps, true)?,
        })
    }

    /// `x = LN(x + dense(MHA(q = x, k, v)))`: self-attention for `kv =
    /// None` (q, k and v projected from `x` in one shared pass,
    /// [`Linear::forward_shared`]), else cross-attention over the keys and
    /// values `kv = (k, v, s)` of `s` encoder rows, projected beforehand
    /// ([`QFormer::cross_keys_values`]).
    fn forward(&self, x: &mut [f32], lq: usize, kv: Option<(&[f32], &[f32], usize)>, heads: usize) {
        let h = self.query.n_out;
        let mut own = None;
        let (q, k, v, s) = match kv {
            None => {
                let (mut q, mut k, mut v) = (vec![0.0; lq * h], vec![0.0; lq * h], vec![0.0; lq * h]);
                Linear::forward_shared(&[&self.query, &self.key, &self.value], x, lq, &mut [&mut q, &mut k, &mut v]);
                let (k, v) = own.insert((k, v));
                (q, &k[..], &v[..], lq)
            }
            Some((k, v, s)) => (self.query.forward(x, lq), k, v, s),
        };
        let mut ctx = vec![0.0; lq * h];
        let dims = AttnDims { lq, lk: s, heads, head_dim: h / heads };
        attention(&q, k, v, dims, ((h / heads) as f32).powf(-0.5), Mask::default(), &mut ctx);
        let out = self.dense.forward(&ctx, lq);
        ops::add_inplace(x, &out);
        self.norm.forward(x);
    }
}

#[derive(Debug)]
struct QFormerLayer {
    attention: AttnBlock,
    crossattention: Option<AttnBlock>,
    intermediate: Linear,
    output: Linear,
    output_norm: LayerNorm,
}

/// `Blip2QFormerModel` (query-only path).
#[derive(Debug)]
pub struct QFormer {
    /// The configuration.
    pub config: QFormerConfig,
    layernorm: LayerNorm,
    layers: Vec<QFormerLayer>,
}

impl QFormer {
    /// Loads `{vb}.layernorm` and `{vb}.encoder.layer.{i}.*`.
    pub fn load(config: QFormerConfig, vb: &VarBuilder<'_>) -> Result<Self, LoadError> {
        let (h, f, eps) = (config.hidden_size, config.intermediate_size, config.layer_norm_eps as f32);
        let mut layers = Vec::with_capacity(config.num_hidden_layers);
        for i in 0..config.num_hidden_layers {
            let l = vb.pp("encoder").pp("layer").pp(i);
            let cross = i % config.cross_attention_frequency == 0;
            layers.push(QFormerLayer {
                attention: AttnBlock::load(&l.pp("attention"), h, h, eps)?,
                crossattention: if cross {
                    Some(AttnBlock::load(&l.pp("crossattention"), h, config.encoder_hidden_size, eps)?)
                } else {
                    None
                },
                intermediate: Linear::load(&l.pp("intermediate_query").pp("dense"), h, f, true)?,
                output: Linear::load(&l.pp("output_query").pp("dense"), f, h, true)?,
                output_norm: LayerNorm::load(&l.pp("output_query").pp("LayerNorm"), h, eps, true)?,
            });
        }
        Ok(QFormer { layernorm: LayerNorm::load(&vb.pp("layernorm"), h, eps, true)?, layers, config })
    }

    /// `queries`: `[nq, hidden]`; `encoder`: `[s, encoder_hidden_size]`
    /// (`s ≥ 1`). Returns `last_hidden_state` `[nq, hidden]`.
    pub fn forward(&self, queries: &[f32], nq: usize, encoder: &[f32], s: usize) -> Vec<f32> {
        // Other workers poll between the layers' parallel regions (see `busy_workers`).
        avblip_tensor::busy_workers(|| self.forward_inner(queries, nq, encoder, s))
    }

    /// The keys and values of every cross-attention layer, `[s, hidden]`
    /// each, in layer order: they read only the encoder, so all of them
    /// are projected in one shared pass (for packed weights, one packing
    /// of the encoder rows and one parallel region instead of one per
    /// layer; the same outputs as layer by layer).
    fn cross_keys_values(&self, encoder: &[f32], s: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
        let cross: Vec<&AttnBlock> = self.layers.iter().filter_map(|l| l.crossattention.as_ref()).collect();
        let h = self.config.hidden_size;
        let mut kv: Vec<(Vec<f32>, Vec<f32>)> = cross.iter().map(|_| (vec![0.0; s * h], vec![0.0; s * h])).collect();
        let layers: Vec<&Linear> = cross.iter().flat_map(|c| [&c.key, &c.value]).collect();
        let mut ys: Vec<&mut [f32]> = kv.iter_mut().flat_map(|(k, v)| [&mut k[..], &mut v[..]]).collect();
        Linear::forward_shared(&layers, encoder, s, &mut ys);
        kv
    }

    fn forward_inner(&self, queries: &[f32], nq: usize, encoder: &[f32], s: usize) -> Vec<f32> {
        let heads = self.config.num_attention_heads;
        let mut x = queries[..nq * self.config.hidden_size].to_vec();
        self.layernorm.forward(&mut x);
        let cross_kv = self.cross_keys_values(encoder, s);
        let mut cross_kv = cross_kv.iter();
        for layer in &self.layers {
            layer.attention.forward(&mut x, nq, None, heads);
            if let Some(cross) = &layer.crossattention {
                let (k, v) = cross_kv.next().expect("one key/value pair per cross-attention layer");
                cross.forward(&mut x, nq, Some((k, v, s)), heads);
            }
            let mut hmid = layer.intermediate.forward(&x, nq);
            ops::gelu(&mut hmid);
            let out = layer.output.forward(&hmid, nq);
            ops::add_inplace(&mut x, &out);
            layer.output_norm.forward(&mut x);
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Weight;
    use avblip_tensor::Buffer;

    /// A 64-bit LCG, values in [-0.25, 0.25).
    struct Rng(u64);
    impl Rng {
        fn vec(&mut self, n: usize) -> Vec<f32> {
            (0..n)
                .map(|_| {
                    self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                    ((self.0 >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.5
                })
                .collect()
        }
        fn linear(&mut self, n_in: usize, n_out: usize) -> Linear {
            let (w, b) = (self.vec(n_in * n_out), self.vec(n_out));
            Linear { weight: Weight::F32(Buffer::owned(w)), bias: Some(Buffer::owned(b)), n_out, n_in }
        }
        fn norm(&mut self, d: usize) -> LayerNorm {
            let w = self.vec(d).iter().map(|v| 1.0 + v).collect();
            LayerNorm { weight: Some(Buffer::owned(w)), bias: Some(Buffer::owned(self.vec(d))), d, eps: 1e-12 }
        }
        fn block(&mut self, h: usize, kv_in: usize) -> AttnBlock {
            AttnBlock {
                query: self.linear(h, h),
                key: self.linear(kv_in, h),
                value: self.linear(kv_in, h),
                dense: self.linear(h, h),
                norm: self.norm(h),
            }
        }
    }

    /// The keys and values of all cross-attention layers, projected in one
    /// pass before the first layer, reach their own layers: the forward
    /// equals one that projects them layer by layer, bit for bit (4 layers,
    /// cross-attention in layers 0 and 2, each with its own weights).
    #[test]
    fn cross_attention_keys_values_reach_their_layers() {
        let (h, f, e, heads, nq, s) = (16, 32, 8, 2, 4, 5);
        let config: QFormerConfig = serde_json::from_value(serde_json::json!({
            "hidden_size": h, "num_hidden_layers": 4, "num_attention_heads": heads,
            "intermediate_size": f, "encoder_hidden_size": e, "cross_attention_frequency": 2,
        }))
        .unwrap();
        let mut rng = Rng(7);
        let layers = (0..4)
            .map(|i| QFormerLayer {
                attention: rng.block(h, h),
                crossattention: (i % 2 == 0).then(|| rng.block(h, e)),
                intermediate: rng.linear(h, f),
                output: rng.linear(f, h),
                output_norm: rng.norm(h),
            })
            .collect();
        let qf = QFormer { config, layernorm: rng.norm(h), layers };
        let (queries, enc) = (rng.vec(nq * h), rng.vec(s * e));
        let got = qf.forward(&queries, nq, &enc, s);

        let mut x = queries.clone();
        qf.layernorm.forward(&mut x);
        for layer in &qf.layers {
            layer.attention.forward(&mut x, nq, None, heads);
            if let Some(cross) = &layer.crossattention {
                let (k, v) = (cross.key.forward(&enc, s), cross.value.forward(&enc, s));
                cross.forward(&mut x, nq, Some((&k, &v, s)), heads);
            }
            let mut hmid = layer.intermediate.forward(&x, nq);
            ops::gelu(&mut hmid);
            let out = layer.output.forward(&hmid, nq);
            ops::add_inplace(&mut x, &out);
            layer.output_norm.forward(&mut x);
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&x));
    }
}
