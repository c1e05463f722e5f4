//! Fused multi-head attention with an online softmax.
//!
//! For every query row `i` and head `h`:
//! `out[i, h] = Σ_j softmax_j(scale · q[i,h]·k[j,h] + key_bias[j]) · v[j,h]`,
//! over the keys `j` the mask allows. The softmax is computed in one pass over
//! the keys (running max and sum, rescaling the accumulator when the max
//! grows, once per block of 64 keys), so no `[Lq, Lk]` score matrix is ever
//! built and K/V are read straight from the cache.
//!
//! Layout: `q` is `[lq, heads·head_dim]`, `k` and `v` are `[lk, heads·head_dim]`
//! (rows of the KV cache), `out` is `[lq, heads·head_dim]`, all row-major, head
//! `h` occupying columns `h·head_dim .. (h+1)·head_dim`.

use rayon::prelude::*;

use crate::ops::exp_f32;

/// Keys scored per block of the online softmax.
const KEY_BLOCK: usize = 64;

/// Which keys each query may see, and additive key biases.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mask<'a> {
    /// Causal: query `i` sees keys `0 ..= past + i` (decoder self-attention,
    /// `past` = number of cached positions before the first query).
    pub causal_past: Option<usize>,
    /// Additive bias per key, `[lk]` (padding masks: 0 for kept keys; HF uses
    /// −10000 for the Q-former self mask and `f32::MIN` for encoder/decoder
    /// padding).
    pub key_bias: Option<&'a [f32]>,
}

/// Shapes of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    /// Query rows.
    pub lq: usize,
    /// Key/value rows.
    pub lk: usize,
    /// Number of heads.
    pub heads: usize,
    /// Width of one head.
    pub head_dim: usize,
}

impl AttnDims {
    fn check(&self, q: &[f32], k: &[f32], v: &[f32], out: &[f32], mask: &Mask<'_>) {
        let w = self.heads * self.head_dim;
        assert!(q.len() >= self.lq * w, "attention: q has {} values, need [{}, {w}]", q.len(), self.lq);
        assert!(k.len() >= self.lk * w, "attention: k has {} values, need [{}, {w}]", k.len(), self.lk);
        assert!(v.len() >= self.lk * w, "attention: v has {} values, need [{}, {w}]", v.len(), self.lk);
        assert!(out.len() >= self.lq * w, "attention: out has {} values, need [{}, {w}]", out.len(), self.lq);
        if let Some(b) = mask.key_bias {
            assert!(b.len() >= self.lk, "attention: key_bias has {} values, need {}", b.len(), self.lk);
        }
    }

    /// Number of keys query `i` may see.
    fn visible(&self, mask: &Mask<'_>, i: usize) -> usize {
        match mask.causal_past {
            Some(p) => (p + i + 1).min(self.lk),
            None => self.lk,
        }
    }
}

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent partial sums: vectorizes, and fixes the summation order.
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Fused attention; see the module docs. Work is split by (query row, head):
/// each output head-slice is computed by one thread.
pub fn attention(q: &[f32], k: &[f32], v: &[f32], dims: AttnDims, scale: f32, mask: Mask<'_>, out: &mut [f32]) {
    dims.check(q, k, v, out, &mask);
    attention_split(q, (k, v), dims.lk, (&[], &[]), dims, scale, mask, out)
}

/// [`attention`] over keys stored in two segments: logical key `j < n0` is
/// row `j` of `(k0, v0)`, key `j ≥ n0` row `j − n0` of `(k1, v1)`;
/// `dims.lk` counts both. Blocks and summation order follow the logical
/// index, so the result is bit-identical to [`attention`] on the
/// concatenation. Beam search keeps the prompt's keys once, shared by every
/// beam, and each beam's generated keys in its own segment.
///
/// # Panics
/// If a segment is shorter than its rows or `n0 > dims.lk`.
#[allow(clippy::too_many_arguments)]
pub fn attention_split(
    q: &[f32],
    (k0, v0): (&[f32], &[f32]),
    n0: usize,
    (k1, v1): (&[f32], &[f32]),
    dims: AttnDims,
    scale: f32,
    mask: Mask<'_>,
    out: &mut [f32],
) {
    let AttnDims { lq, heads, head_dim: d, .. } = dims;
    let w = heads * d;
    assert!(n0 <= dims.lk, "attention: {n0} shared keys of {}", dims.lk);
    let n1 = dims.lk - n0;
    assert!(k0.len() >= n0 * w && v0.len() >= n0 * w, "attention: shared segment shorter than {n0} rows");
    assert!(k1.len() >= n1 * w && v1.len() >= n1 * w, "attention: own segment shorter than {n1} rows");
    assert!(q.len() >= lq * w && out.len() >= lq * w, "attention: q/out shorter than [{lq}, {w}]");
    if let Some(b) = mask.key_bias {
        assert!(b.len() >= dims.lk, "attention: key_bias has {} values, need {}", b.len(), dims.lk);
    }
    if lq == 0 || w == 0 {
        return;
    }
    let one = |(idx, o): (usize, &mut [f32])| {
        let (i, h) = (idx / heads, idx % heads);
        let qi = &q[i * w + h * d..i * w + (h + 1) * d];
        let (mut m, mut l) = (f32::NEG_INFINITY, 0.0f32);
        o.fill(0.0);
        let n = dims.visible(&mask, i);
        // Keys in blocks: scores of a block first, then one rescale per block
        // and a vectorizable exp over the block (flash-attention style).
        let mut scores = [0.0f32; KEY_BLOCK];
        for j0 in (0..n).step_by(KEY_BLOCK) {
            let nb = KEY_BLOCK.min(n - j0);
            let sc = &mut scores[..nb];
            for (t, sj) in sc.iter_mut().enumerate() {
                let j = j0 + t;
                let kj = if j < n0 {
                    &k0[j * w + h * d..j * w + (h + 1) * d]
                } else {
                    &k1[(j - n0) * w + h * d..(j - n0) * w + (h + 1) * d]
                };
                *sj = dot(qi, kj) * scale + mask.key_bias.map_or(0.0, |b| b[j]);
            }
            let bm = sc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if bm == f32::NEG_INFINITY {
                continue; // every key of the block is masked with -inf: they contribute nothing
            }
            if bm > m {
                // New running max: rescale what was accumulated so far.
                let c = exp_f32(m - bm);
                l *= c;
                o.iter_mut().for_each(|a| *a *= c);
                m = bm;
            }
            for sj in sc.iter_mut() {
                *sj = exp_f32(*sj - m);
            }
            for (t, &p) in sc.iter().enumerate() {
                let j = j0 + t;
                l += p;
                let vj = if j < n0 {
                    &v0[j * w + h * d..j * w + (h + 1) * d]
                } else {
                    &v1[(j - n0) * w + h * d..(j - n0) * w + (h + 1) * d]
                };
                for (a, &x) in o.iter_mut().zip(vj) {
                    *a += p * x;
                }
            }
        }
        if l > 0.0 {
            let inv = 1.0 / l;
            o.iter_mut().for_each(|a| *a *= inv);
        }
    };
    let out = &mut out[..lq * w];
    if rayon::current_num_threads() == 1 || lq * heads == 1 {
        out.chunks_mut(d).enumerate().for_each(one);
    } else {
        out.par_chunks_mut(d).enumerate().for_each(one);
    }
}

/// Reference twin of [`attention`]: build the score row, soft-max it in f64,
/// take the weighted sum of values. Masked-out keys are skipped.
pub fn attention_ref(q: &[f32], k: &[f32], v: &[f32], dims: AttnDims, scale: f32, mask: Mask<'_>, out: &mut [f32]) {
    dims.check(q, k, v, out, &mask);
    let AttnDims { lq, heads, head_dim: d, .. } = dims;
    let w = heads * d;
    for i in 0..lq {
        let n = dims.visible(&mask, i);
        for h in 0..heads {
            let scores: Vec<f64> = (0..n)
                .map(|j| {
                    let s: f64 = (0..d).map(|t| q[i * w + h * d + t] as f64 * k[j * w + h * d + t] as f64).sum();
                    s * scale as f64 + mask.key_bias.map_or(0.0, |b| b[j] as f64)
                })
                .collect();
            let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            for t in 0..d {
                let acc: f64 = (0..n).map(|j| e[j] * v[j * w + h * d + t] as f64).sum();
                out[i * w + h * d + t] = if n == 0 { 0.0 } else { (acc / sum) as f32 };
            }
        }
    }
}
