//! Row-wise elementwise kernels: LayerNorm, GELU (erf), ReLU, softmax.
//!
//! Each fast function has a `*_ref` twin written straight from the formula in
//! f64; the tests hold the two together.

use rayon::prelude::*;

/// Rows per rayon task for row-wise kernels (fixed, so results do not depend on
/// the thread count; every row is computed by one thread anyway).
const ROWS_PER_TASK: usize = 16;

/// In-place LayerNorm over rows of width `d`:
/// `y = (x − mean) / sqrt(var + eps) · gamma + beta`, biased variance, as
/// `torch.nn.LayerNorm`. `gamma`/`beta` may be absent (no affine).
pub fn layer_norm(x: &mut [f32], d: usize, gamma: Option<&[f32]>, beta: Option<&[f32]>, eps: f32) {
    if d == 0 {
        return;
    }
    let row = |r: &mut [f32]| {
        // Two passes in f64: mean, then the centered second moment.
        let mean = r.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var = r.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for (j, v) in r.iter_mut().enumerate() {
            let mut y = ((*v as f64 - mean) * inv) as f32;
            if let Some(g) = gamma {
                y *= g[j];
            }
            if let Some(b) = beta {
                y += b[j];
            }
            *v = y;
        }
    };
    x.par_chunks_mut(d * ROWS_PER_TASK).for_each(|rows| rows.chunks_exact_mut(d).for_each(row));
}

/// Reference twin of [`layer_norm`], one row at a time, written as the formula.
pub fn layer_norm_ref(x: &mut [f32], d: usize, gamma: Option<&[f32]>, beta: Option<&[f32]>, eps: f32) {
    if d == 0 {
        return;
    }
    for r in x.chunks_exact_mut(d) {
        let n = d as f64;
        let mean: f64 = r.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var: f64 = r.iter().map(|&v| (v as f64 - mean) * (v as f64 - mean)).sum::<f64>() / n;
        for j in 0..d {
            let norm = (r[j] as f64 - mean) / (var + eps as f64).sqrt();
            let g = gamma.map_or(1.0, |g| g[j] as f64);
            let b = beta.map_or(0.0, |b| b[j] as f64);
            r[j] = (norm * g + b) as f32;
        }
    }
}

/// Exact (erf) GELU, `0.5·x·(1 + erf(x/√2))`, as `torch.nn.functional.gelu`
/// with `approximate="none"` and HF's `ACT2FN["gelu"]`.
pub fn gelu(x: &mut [f32]) {
    x.par_chunks_mut(4096).for_each(|c| {
        for v in c {
            let t = *v as f64;
            *v = (0.5 * t * (1.0 + libm::erf(t * std::f64::consts::FRAC_1_SQRT_2))) as f32;
        }
    });
}

/// Reference twin of [`gelu`] on one value.
pub fn gelu_ref(x: f32) -> f32 {
    let t = x as f64;
    (t * 0.5 * (1.0 + libm::erf(t / 2f64.sqrt()))) as f32
}

/// In-place ReLU.
pub fn relu(x: &mut [f32]) {
    for v in x {
        // `max` would turn NaN into 0; keep NaN visible like torch.relu. A
        // select, not a conditional store, so it vectorizes.
        *v = if *v < 0.0 { 0.0 } else { *v };
    }
}

/// In-place softmax over rows of width `d` (max-subtracted, f32 exp, f64 sum).
pub fn softmax(x: &mut [f32], d: usize) {
    if d == 0 {
        return;
    }
    for r in x.chunks_exact_mut(d) {
        let max = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0f64;
        for v in r.iter_mut() {
            *v = (*v - max).exp();
            sum += *v as f64;
        }
        let inv = (1.0 / sum) as f32;
        for v in r.iter_mut() {
            *v *= inv;
        }
    }
}

/// Reference twin of [`softmax`], written in f64.
pub fn softmax_ref(x: &mut [f32], d: usize) {
    if d == 0 {
        return;
    }
    for r in x.chunks_exact_mut(d) {
        let max = r.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
        let sum: f64 = r.iter().map(|&v| (v as f64 - max).exp()).sum();
        for v in r.iter_mut() {
            *v = ((*v as f64 - max).exp() / sum) as f32;
        }
    }
}

/// `e^x` in f32, branch-free so loops over slices vectorize: Cephes `expf`
/// (range reduction by ln 2 in two parts, degree-6 polynomial, exponent bits),
/// within 2 ulp of the true value on `[-87, 88]`; 0 below, `inf` above.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let under = x < -87.336_55;
    let x = x.clamp(-87.336_55, 88.376_26);
    // Round x·log2(e) to the nearest integer with the 1.5·2^23 trick (vectorizes without SSE4.1).
    let n = (x * LOG2E + 12_582_912.0) - 12_582_912.0;
    let r = x - n * C1 - n * C2;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 5e-1;
    let y = p * z + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if under { 0.0 } else { y * scale }
}

/// In-place log-softmax over rows of width `d`: `x − max − ln Σ exp(x − max)`,
/// the formula `torch.log_softmax` uses; the sum is accumulated in f64.
pub fn log_softmax(x: &mut [f32], d: usize) {
    if d == 0 {
        return;
    }
    for r in x.chunks_exact_mut(d) {
        let max = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut acc = [0.0f64; 8];
        let chunks = r.chunks_exact(8);
        let tail: f64 = chunks.remainder().iter().map(|&v| exp_f32(v - max) as f64).sum();
        for c in chunks {
            for l in 0..8 {
                acc[l] += exp_f32(c[l] - max) as f64;
            }
        }
        let sum = acc.iter().sum::<f64>() + tail;
        let lse = sum.ln() as f32;
        for v in r.iter_mut() {
            *v = *v - max - lse;
        }
    }
}

/// Reference twin of [`log_softmax`], written in f64.
pub fn log_softmax_ref(x: &mut [f32], d: usize) {
    if d == 0 {
        return;
    }
    for r in x.chunks_exact_mut(d) {
        let max = r.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
        let lse = max + r.iter().map(|&v| (v as f64 - max).exp()).sum::<f64>().ln();
        for v in r.iter_mut() {
            *v = (*v as f64 - lse) as f32;
        }
    }
}

/// `x[i, :] += b` for every row of width `b.len()`.
pub fn add_bias(x: &mut [f32], b: &[f32]) {
    if b.is_empty() {
        return;
    }
    for r in x.chunks_exact_mut(b.len()) {
        for (v, &bv) in r.iter_mut().zip(b) {
            *v += bv;
        }
    }
}

/// `x += y` elementwise.
pub fn add_inplace(x: &mut [f32], y: &[f32]) {
    assert_eq!(x.len(), y.len(), "add_inplace: lengths differ");
    for (a, &b) in x.iter_mut().zip(y) {
        *a += b;
    }
}
