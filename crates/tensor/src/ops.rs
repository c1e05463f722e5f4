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
/// with `approximate="none"` and HF's `ACT2FN["gelu"]`, in f32 without a
/// per-value libm call, so the loop vectorizes (`gelu_one` has the formulas).
///
/// Accuracy against the f64 formula ([`gelu_ref`] before its rounding to
/// f32), measured on every 97th f32 in [−20, 20] by the test
/// `gelu_is_within_its_bound` (its bounds in parentheses): 1.06 ulp on
/// \[−0.5, 1\] and 1.01 above 1 (1.25), 2.54 ulp on \[−1, −0.5\] (3). Below −1,
/// where |GELU| < 0.16, the error stays under 4.0·10⁻⁸ absolute (5·10⁻⁸)
/// while its relative size grows: exp's argument −x²/2 carries an f32
/// rounding. PyTorch's own CPU kernel evaluates erf with a 1.5·10⁻⁷ absolute
/// error (Abramowitz–Stegun 7.1.26).
///
/// Every operation is an IEEE one (the fused multiply-adds are `mul_add`),
/// so the AVX-512 and AVX2 builds return the portable build's bits (tested).
///
/// Measured (int8 Q-former forward, 12 layers × 32 × 3072 values, 2 threads,
/// Zen 4): per-value `libm::erf` in f64 took 6.2 ms of 66, and perf counted
/// 3.7 % of the samples in it; this loop has 1.6 %, and criterion
/// qformer-int8 read 59.5 / 58.2 / 49.9 / 50.5 ms against 65.0 / 62.8 / 54.0
/// / 56.1 ms before (alternating).
pub fn gelu(x: &mut [f32]) {
    let build = GeluBuild::best();
    x.par_chunks_mut(GELU_CHUNK).for_each(|c| gelu_with(build, c));
}

/// Values per GELU task.
const GELU_CHUNK: usize = 4096;

/// A build of [`gelu`]'s loop: the same source compiled for wider vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GeluBuild {
    /// AVX-512 F (16 lanes).
    Avx512,
    /// AVX2 and FMA (8 lanes).
    Avx2,
    /// The baseline build (`mul_add` is a libm call where the target has no FMA).
    Portable,
}

impl GeluBuild {
    const ALL: [GeluBuild; 3] = [GeluBuild::Avx512, GeluBuild::Avx2, GeluBuild::Portable];

    /// Every build this CPU can run, widest first.
    pub fn available() -> Vec<GeluBuild> {
        GeluBuild::ALL.into_iter().filter(|b| b.runs_here()).collect()
    }

    /// The widest build this CPU can run (what [`gelu`] uses).
    pub fn best() -> GeluBuild {
        GeluBuild::ALL.into_iter().find(|b| b.runs_here()).unwrap_or(GeluBuild::Portable)
    }

    /// Whether this CPU can run the build.
    pub fn runs_here(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            GeluBuild::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            GeluBuild::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            GeluBuild::Portable => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

/// [`gelu`] of `c` on this thread with `build`.
///
/// # Panics
/// If this CPU cannot run `build` ([`GeluBuild::runs_here`]).
pub fn gelu_with(build: GeluBuild, c: &mut [f32]) {
    assert!(build.runs_here(), "gelu_with: this CPU cannot run the {build:?} build");
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512(c: &mut [f32]) {
            gelu_portable(c)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(c: &mut [f32]) {
            gelu_portable(c)
        }
        match build {
            // SAFETY: AVX-512 F (which implies AVX2 and FMA) was detected (runs_here).
            GeluBuild::Avx512 => return unsafe { avx512(c) },
            // SAFETY: AVX2 and FMA were detected (runs_here).
            GeluBuild::Avx2 => return unsafe { avx2(c) },
            GeluBuild::Portable => {}
        }
    }
    gelu_portable(c)
}

/// [`gelu`] of a slice on one thread, in the baseline build.
#[inline(always)]
fn gelu_portable(c: &mut [f32]) {
    for v in c {
        *v = gelu_one(*v);
    }
}

/// `R(u)`, lowest degree first (weights-tools/avblip_tools/fit_gelu.py, C = 0.5).
const GELU_R: [f32; 13] = [
    -1.0900371,
    0.49286214,
    -0.078629605,
    -0.035808023,
    0.02095497,
    0.0010148912,
    -0.005766792,
    0.0022931818,
    0.00072322186,
    -0.0011022033,
    0.00023756435,
    0.0002094502,
    -9.883362e-05,
];
/// `P(s)`, lowest degree first (weights-tools/avblip_tools/fit_gelu.py, s ≤ 1.0).
const GELU_P: [f32; 7] =
    [0.3989423, -0.06649038, 0.00997355, -0.0011872889, 0.00011532113, -9.274743e-06, 5.3737807e-07];

/// GELU of one value, branch-free so loops over slices vectorize. With
/// `a = |x|`, both formulas are fitted by weights-tools/avblip_tools/fit_gelu.py:
/// - `|x| ≤ 1`: `x/2 + s·P(s)`, `s = x²`, `P(s) = erf(x/√2)/(2x)` (degree 6);
/// - otherwise `max(x, 0) − a·Q(a)` with `Q(a) = Φ(−a) = t·exp(−a²/2 + R(u))`,
///   `t = 1/(1 + a/2)`, `u = 2t − 1 = (1 − a/2)/(1 + a/2)` (degree 12 in u,
///   the Chebyshev erfc shape: u runs over (−1, 1] as a runs over [0, ∞)).
///
/// NaN stays NaN, +∞ gives +∞ and −∞ gives NaN, as the f64 formula does.
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let s = x * x;
    let near = s.mul_add(GELU_P.iter().rev().fold(0.0f32, |p, &c| p.mul_add(s, c)), 0.5 * x);
    let a = x.abs();
    let h = 0.5 * a;
    let u = (1.0 - h) / (1.0 + h);
    let t = u.mul_add(0.5, 0.5);
    let r = GELU_R.iter().rev().fold(0.0f32, |r, &c| r.mul_add(u, c));
    let q = t * exp_f32((-h).mul_add(a, r));
    let relu = if x > 0.0 { x } else { 0.0 };
    let far = (-a).mul_add(q, relu);
    let y = if a <= 1.0 { near } else { far };
    if x == f32::INFINITY { x } else { y }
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
    let shifted = x * LOG2E + 12_582_912.0;
    let n = shifted - 12_582_912.0;
    let r = x - n * C1 - n * C2;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 5e-1;
    let y = p * z + r + 1.0;
    // 2^n from the shifted value's low mantissa bits, which hold n: `n as i32`
    // would be a saturating conversion, and LLVM does that one lane at a time.
    let scale = f32::from_bits(shifted.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23);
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
