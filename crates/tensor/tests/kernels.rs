//! Every kernel against its scalar reference twin, over awkward sizes.

use avblip_tensor::ThreadPool;
use avblip_tensor::attention::{
    AttnDims, GEMM_MIN_LQ, Mask, attention, attention_beams, attention_ref, attention_split, attention_split_variant,
};
use avblip_tensor::matmul::{COL_BLOCK, linear, linear_ref};
use avblip_tensor::ops::*;

/// Small deterministic generator (xorshift) so tests need no rand crate.
struct Rng(u64);
impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next_f32()).collect()
    }
}

fn assert_close(got: &[f32], want: &[f32], atol: f32, rtol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let mut bad = Vec::new();
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        // Negated on purpose: NaN must count as a mismatch.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !((g - w).abs() <= atol + rtol * w.abs()) {
            bad.push((i, g, w));
        }
    }
    assert!(bad.is_empty(), "{what}: {} mismatches, first {:?}", bad.len(), &bad[..bad.len().min(5)]);
}

const SIZES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 7, 13),
    (1, 300, 33),
    (2, 1, 9),
    (3, 129, 17),
    (16, 1, 1),
    (63, 2, 10),
    (5, 2 * COL_BLOCK + 3, 65),
    (0, 4, 4),
    (4, 0, 4),
    (4, 5, 0),
    (0, 0, 4),
];

#[test]
fn linear_matches_reference() {
    let pool = ThreadPool::new(2).unwrap();
    let mut rng = Rng(1);
    for &(m, n, k) in SIZES {
        let (x, w, b) = (rng.vec(m * k), rng.vec(n * k), rng.vec(n));
        for bias in [None, Some(&b[..])] {
            let mut got = vec![f32::NAN; m * n];
            let mut want = vec![0.0; m * n];
            pool.install(|| linear(&x, m, k, &w, bias, n, &mut got));
            linear_ref(&x, m, k, &w, bias, n, &mut want);
            assert_close(&got, &want, 1e-5, 1e-5, &format!("linear m={m} n={n} k={k} bias={}", bias.is_some()));
        }
    }
}

#[test]
fn linear_is_bitwise_identical_at_1_and_2_threads() {
    let (p1, p2) = (ThreadPool::new(1).unwrap(), ThreadPool::new(2).unwrap());
    let mut rng = Rng(2);
    for &(m, n, k) in &[(1, 1000, 300), (37, 700, 129), (64, 2 * COL_BLOCK + 1, 256)] {
        let (x, w, b) = (rng.vec(m * k), rng.vec(n * k), rng.vec(n));
        let (mut y1, mut y2) = (vec![0.0; m * n], vec![0.0; m * n]);
        p1.install(|| linear(&x, m, k, &w, Some(&b), n, &mut y1));
        p2.install(|| linear(&x, m, k, &w, Some(&b), n, &mut y2));
        assert!(y1.iter().zip(&y2).all(|(a, b)| a.to_bits() == b.to_bits()), "m={m} n={n} k={k}");
    }
}

#[test]
fn attention_matches_reference() {
    let pool = ThreadPool::new(2).unwrap();
    let mut rng = Rng(3);
    for &(lq, lk, heads, d) in
        &[(1, 1, 1, 1), (1, 17, 4, 8), (5, 5, 2, 7), (32, 100, 12, 64), (3, 9, 3, 13), (0, 4, 2, 4), (2, 0, 2, 4)]
    {
        let w = heads * d;
        let (q, k, v) = (rng.vec(lq * w), rng.vec(lk * w), rng.vec(lk * w));
        let bias: Vec<f32> = (0..lk).map(|j| if j % 3 == 1 { f32::MIN } else { 0.1 * j as f32 }).collect();
        let masks = [
            Mask::default(),
            Mask { causal_past: Some(lk.saturating_sub(lq)), key_bias: None },
            Mask { causal_past: None, key_bias: Some(&bias) },
            Mask { causal_past: Some(lk.saturating_sub(lq)), key_bias: Some(&bias) },
        ];
        for (mi, mask) in masks.iter().enumerate() {
            let dims = AttnDims { lq, lk, heads, head_dim: d };
            let (mut got, mut want) = (vec![f32::NAN; lq * w], vec![0.0; lq * w]);
            pool.install(|| attention(&q, &k, &v, dims, 0.37, *mask, &mut got));
            attention_ref(&q, &k, &v, dims, 0.37, *mask, &mut want);
            assert_close(&got, &want, 1e-5, 1e-4, &format!("attention lq={lq} lk={lk} h={heads} d={d} mask#{mi}"));
        }
    }
}

#[test]
fn attention_is_bitwise_identical_at_1_and_2_threads() {
    let (p1, p2) = (ThreadPool::new(1).unwrap(), ThreadPool::new(2).unwrap());
    let mut rng = Rng(4);
    let (lq, lk, heads, d) = (7, 50, 4, 16);
    let (q, k, v) = (rng.vec(lq * heads * d), rng.vec(lk * heads * d), rng.vec(lk * heads * d));
    let dims = AttnDims { lq, lk, heads, head_dim: d };
    let mask = Mask { causal_past: Some(lk - lq), key_bias: None };
    let (mut a, mut b) = (vec![0.0; lq * heads * d], vec![0.0; lq * heads * d]);
    p1.install(|| attention(&q, &k, &v, dims, 0.25, mask, &mut a));
    p2.install(|| attention(&q, &k, &v, dims, 0.25, mask, &mut b));
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn split_keys_are_bitwise_the_concatenation() {
    // Beam search's shared prompt segment + a beam's own keys must give exactly
    // what one contiguous cache gives, wherever the split falls (inside a
    // 64-key block, on its edge, all shared, nothing shared).
    // Head widths: 8-key score groups with 2 and 10 registers of columns
    // (OPT-2.7B: 80), the 96-column register block plus a remainder, and a
    // width that is no multiple of 8 (per-key dot products, scalar tail).
    let mut rng = Rng(9);
    for (lq, lk, heads, d) in [
        (1usize, 1usize, 4usize, 16usize),
        (1, 70, 4, 16),
        (3, 130, 4, 16),
        (5, 200, 4, 16),
        (4, 75, 2, 80),
        (3, 70, 1, 104),
        (2, 67, 2, 20),
    ] {
        let w = heads * d;
        let (q, k, v) = (rng.vec(lq * w), rng.vec(lk * w), rng.vec(lk * w));
        let dims = AttnDims { lq, lk, heads, head_dim: d };
        let mask = Mask { causal_past: Some(lk - lq), key_bias: None };
        let mut want = vec![0.0; lq * w];
        attention(&q, &k, &v, dims, 0.3, mask, &mut want);
        for n0 in [0, 1, lk / 2, 63.min(lk), 64.min(lk), lk] {
            let mut got = vec![0.0; lq * w];
            let (k0, k1) = k.split_at(n0 * w);
            let (v0, v1) = v.split_at(n0 * w);
            attention_split(&q, (k0, v0), n0, (k1, v1), dims, 0.3, mask, &mut got);
            assert!(
                got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "lq {lq} lk {lk}: split at {n0} differs"
            );
            // The baseline (SSE2) build of the per-head loop gives the same bits as the AVX2 one.
            let mut base = vec![0.0; lq * w];
            attention_split_variant(false, false, &q, (k0, v0), n0, (k1, v1), dims, 0.3, mask, &mut base);
            assert!(
                base.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "lq {lq} lk {lk}: baseline build differs at split {n0}"
            );
        }
    }
}

#[test]
fn beams_attention_is_bitwise_per_sequence_attention() {
    // Decode with b beams: a shared prompt of n0 keys plus each beam's own keys.
    let (p1, p2) = (ThreadPool::new(1).unwrap(), ThreadPool::new(2).unwrap());
    let mut rng = Rng(11);
    let (heads, d) = (4, 20);
    let w = heads * d;
    for (b, n0, own) in [(5usize, 70usize, 3usize), (2, 64, 0), (3, 0, 9), (4, 130, 1)] {
        let lk = n0 + own;
        let q = rng.vec(b * w);
        let (k0, v0) = (rng.vec(n0 * w), rng.vec(n0 * w));
        let owns: Vec<(Vec<f32>, Vec<f32>)> = (0..b).map(|_| (rng.vec(own * w), rng.vec(own * w))).collect();
        let views: Vec<(&[f32], &[f32])> = owns.iter().map(|(k, v)| (&k[..], &v[..])).collect();
        let mut want = vec![0.0; b * w];
        for (s, (k1, v1)) in views.iter().enumerate() {
            let dims = AttnDims { lq: 1, lk, heads, head_dim: d };
            let mask = Mask { causal_past: Some(lk - 1), key_bias: None };
            attention_split(
                &q[s * w..(s + 1) * w],
                (&k0, &v0),
                n0,
                (k1, v1),
                dims,
                0.2,
                mask,
                &mut want[s * w..(s + 1) * w],
            );
        }
        for pool in [&p1, &p2] {
            let mut got = vec![0.0; b * w];
            pool.install(|| attention_beams(&q, (&k0, &v0), n0, &views, lk, heads, d, 0.2, &mut got));
            assert!(got.iter().zip(&want).all(|(a, c)| a.to_bits() == c.to_bits()), "b {b} n0 {n0} own {own}");
        }
    }
}

#[test]
fn query_blocking_changes_no_bit() {
    // Queries blocked per head (key block outer, query inner) against one
    // task per (query, head): causal prefill with a cache, key-bias masks
    // (Q-former), cross-attention; 1 and 2 threads.
    let (p1, p2) = (ThreadPool::new(1).unwrap(), ThreadPool::new(2).unwrap());
    let mut rng = Rng(21);
    for (lq, lk, heads, d, causal, bias) in [
        (300usize, 300usize, 4usize, 20usize, true, false),
        (7, 90, 3, 16, true, false),
        (32, 32, 4, 16, false, true),
        (32, 100, 2, 64, false, false),
    ] {
        let w = heads * d;
        let (q, k, v) = (rng.vec(lq * w), rng.vec(lk * w), rng.vec(lk * w));
        let kb: Vec<f32> = (0..lk).map(|j| if j % 5 == 3 { -10000.0 } else { 0.0 }).collect();
        let dims = AttnDims { lq, lk, heads, head_dim: d };
        let mask = Mask { causal_past: causal.then(|| lk - lq), key_bias: bias.then_some(&kb[..]) };
        let mut want = vec![0.0; lq * w];
        attention_split_variant(true, true, &q, (&k, &v), lk, (&[], &[]), dims, 0.3, mask, &mut want);
        for pool in [&p1, &p2] {
            let mut got = vec![0.0; lq * w];
            pool.install(|| {
                attention_split_variant(true, false, &q, (&k, &v), lk, (&[], &[]), dims, 0.3, mask, &mut got)
            });
            assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "lq {lq} lk {lk} heads {heads}");
        }
    }
}

#[test]
fn gemm_attention_matches_reference_and_is_thread_invariant() {
    // From GEMM_MIN_LQ query rows attention runs as two GEMMs per head:
    // causal prefill (from an empty cache and after one), key-bias masks
    // with -inf-like biases, cross-attention, keys in two segments; against
    // the f64 reference, the fused loop, and bitwise at 1 and 2 threads.
    let (p1, p2) = (ThreadPool::new(1).unwrap(), ThreadPool::new(2).unwrap());
    let mut rng = Rng(31);
    for (lq, lk, heads, d, causal, bias, n0) in [
        (GEMM_MIN_LQ, GEMM_MIN_LQ, 4usize, 20usize, true, false, 0usize),
        (300, 300, 2, 80, true, false, 0),
        (70, 90, 3, 16, true, false, 50),
        (64, 64, 2, 16, false, true, 64),
        (100, 37, 2, 64, false, false, 10),
        // The Q-former's self- and cross-attention (32 queries, 12 × 64).
        (32, 32, 12, 64, false, true, 0),
        (32, 100, 12, 64, false, false, 0),
    ] {
        let w = heads * d;
        let (q, k, v) = (rng.vec(lq * w), rng.vec(lk * w), rng.vec(lk * w));
        let kb: Vec<f32> = (0..lk).map(|j| if j % 5 == 3 { f32::MIN } else { 0.01 * j as f32 }).collect();
        let dims = AttnDims { lq, lk, heads, head_dim: d };
        let mask = Mask { causal_past: causal.then(|| lk - lq), key_bias: bias.then_some(&kb[..]) };
        let (k0, k1) = k.split_at(n0 * w);
        let (v0, v1) = v.split_at(n0 * w);
        let (mut want, mut fused) = (vec![0.0; lq * w], vec![0.0; lq * w]);
        attention_ref(&q, &k, &v, dims, 0.3, mask, &mut want);
        attention_split_variant(true, false, &q, (&k, &v), lk, (&[], &[]), dims, 0.3, mask, &mut fused);
        let mut first: Option<Vec<f32>> = None;
        for pool in [&p1, &p2] {
            let mut got = vec![f32::NAN; lq * w];
            pool.install(|| attention_split(&q, (k0, v0), n0, (k1, v1), dims, 0.3, mask, &mut got));
            let what = format!("gemm attention lq {lq} lk {lk} d {d} split {n0}");
            assert_close(&got, &want, 1e-5, 1e-4, &what);
            assert_close(&got, &fused, 1e-5, 1e-4, &format!("{what} vs fused"));
            match &first {
                None => first = Some(got),
                Some(f) => {
                    assert!(f.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{what}: 1 vs 2 threads")
                }
            }
        }
    }
}

#[test]
fn rowwise_kernels_match_reference() {
    let pool = ThreadPool::new(2).unwrap();
    let mut rng = Rng(5);
    for &(rows, d) in &[(1, 1), (1, 7), (3, 33), (40, 16), (0, 8), (5, 768)] {
        let x: Vec<f32> = rng.vec(rows * d).iter().map(|v| v * 4.0 + 1.0).collect();
        let (g, b) = (rng.vec(d), rng.vec(d));
        for (gamma, beta) in [(None, None), (Some(&g[..]), Some(&b[..]))] {
            let (mut got, mut want) = (x.clone(), x.clone());
            pool.install(|| layer_norm(&mut got, d, gamma, beta, 1e-5));
            layer_norm_ref(&mut want, d, gamma, beta, 1e-5);
            assert_close(&got, &want, 1e-6, 1e-5, &format!("layer_norm {rows}x{d}"));
        }
        let (mut got, mut want) = (x.clone(), x.clone());
        softmax(&mut got, d);
        softmax_ref(&mut want, d);
        assert_close(&got, &want, 1e-7, 1e-5, &format!("softmax {rows}x{d}"));
        let (mut got, mut want) = (x.clone(), x.clone());
        log_softmax(&mut got, d);
        log_softmax_ref(&mut want, d);
        assert_close(&got, &want, 1e-5, 1e-5, &format!("log_softmax {rows}x{d}"));
        let mut got = x.clone();
        pool.install(|| gelu(&mut got));
        let want: Vec<f32> = x.iter().map(|&v| gelu_ref(v)).collect();
        assert_close(&got, &want, 4e-8, 4e-7, &format!("gelu {rows}x{d}"));
    }
}

/// The f64 GELU, not rounded: what [`gelu`]'s documented bound is measured against.
fn gelu_f64(x: f32) -> f64 {
    let t = x as f64;
    0.5 * t * (1.0 + libm::erf(t * std::f64::consts::FRAC_1_SQRT_2))
}

/// The spacing of f32 values at `|v|` (the size of one unit in the last place).
fn ulp_at(v: f64) -> f64 {
    let w = (v.abs() as f32).max(f32::MIN_POSITIVE);
    (f32::from_bits(w.to_bits() + 1) - w) as f64
}

#[test]
fn gelu_is_within_its_bound() {
    // Every 97th f32 in [−20, 20], both signs, through the pool (the widest
    // vector build this CPU has), and through every build on one thread.
    let top = 20.0f32.to_bits();
    let x: Vec<f32> = (0..=top).step_by(97).flat_map(|b| [f32::from_bits(b), -f32::from_bits(b)]).collect();
    let pool = ThreadPool::new(2).unwrap();
    let mut got = x.clone();
    pool.install(|| gelu(&mut got));
    let builds = GeluBuild::available();
    assert_eq!(*builds.last().unwrap(), GeluBuild::Portable);
    for build in builds {
        let mut b = x.clone();
        gelu_with(build, &mut b);
        let same = got.iter().zip(&b).filter(|(a, b)| a.to_bits() == b.to_bits()).count();
        assert_eq!(same, x.len(), "gelu_with({build:?}) must return the bits of the other builds");
    }
    // Measured on this sample: 3.98e-8 absolute below −1, 2.54 ulp on
    // [−1, −0.5], 1.06 on [−0.5, 1] and 1.01 above.
    for (&xi, &g) in x.iter().zip(&got) {
        let want = gelu_f64(xi);
        let err = (g as f64 - want).abs();
        let ok = if xi < -1.0 {
            err <= 5e-8
        } else if xi < -0.5 {
            err <= 3.0 * ulp_at(want)
        } else {
            err <= 1.25 * ulp_at(want)
        };
        assert!(ok, "gelu({xi:e}) = {g:e}, want {want:e}: off by {err:e} ({} ulp)", err / ulp_at(want));
    }
    // Far out the result is max(x, 0) up to the tail's underflow; the specials
    // behave as the f64 formula does.
    let mut v = [f32::MAX, -f32::MAX, 1e30, -1e30, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 0.0, -0.0];
    gelu(&mut v);
    assert_eq!(&v[..4], &[f32::MAX, 0.0, 1e30, 0.0]);
    assert_eq!(v[4], f32::INFINITY);
    assert!(v[5].is_nan() && v[6].is_nan(), "gelu(−∞) and gelu(NaN) are NaN, as 0.5·x·(1 + erf) is");
    assert_eq!(&v[7..], &[0.0, 0.0]);
}

#[test]
fn gelu_is_the_erf_variant() {
    // torch.nn.functional.gelu(torch.tensor([1.0, -0.5, 3.0], dtype=torch.float64))
    let mut x = [1.0f32, -0.5, 3.0];
    gelu(&mut x);
    let want = [0.841_344_8_f32, -0.154_268_77, 2.995_950_2];
    assert_close(&x, &want, 0.0, 1e-7, "gelu values");
    // The tanh approximation differs here by ~1.6e-4 — enough to tell them apart.
    assert!((gelu_ref(1.0) - 0.841192f32).abs() > 1e-4);
}

#[test]
fn relu_keeps_nan() {
    let mut x = [-1.0f32, 0.0, 2.0, f32::NAN];
    relu(&mut x);
    assert_eq!(&x[..3], &[0.0, 0.0, 2.0]);
    assert!(x[3].is_nan());
}

#[test]
fn exp_f32_is_within_2_ulp() {
    let mut worst = 0.0f64;
    let mut x = -87.0f32;
    while x < 88.0 {
        let want = (x as f64).exp();
        let got = exp_f32(x) as f64;
        worst = worst.max((got - want).abs() / want);
        x += 0.001_37;
    }
    assert!(worst < 2.5e-7, "max relative error {worst:e}");
    assert_eq!(exp_f32(-100.0), 0.0);
    assert_eq!(exp_f32(0.0), 1.0);
    assert!(exp_f32(f32::NEG_INFINITY) == 0.0);
}
