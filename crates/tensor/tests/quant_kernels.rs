//! Quantized kernels: every kernel this host supports against the scalar
//! twin, quantization error bounds, and 1-vs-2-thread bitwise determinism.
//!
//! Tolerance for GEMV (`m <= GEMV_MAX_M`): the SIMD kernels add the same
//! products as the scalar twin in a different order (vector lanes, then a
//! horizontal sum). Each result is within `γ_k · Σ|w_j x_j|` of the exact
//! value (`γ_k ≈ k · 2⁻²⁴`), so two of them differ by at most
//! `(k + groups + 2) · ε · Σ|w_j x_j|` with `ε = 2⁻²³` (the extra terms
//! cover the per-group scale multiply-adds). Prefill (`m > GEMV_MAX_M`)
//! dequantizes bit-identically and runs the same faer product, so there the
//! kernels must agree bit for bit, except the `amx` kernel's int8 / int4
//! prefill.
//!
//! AMX prefill (int8 / int4, `m > GEMV_MAX_M`): bf16 tiles on split
//! operands (see `kernels/x86_64_amx.rs`). Against the exact product of the
//! dequantized weights and the f32 activations, with `P = Σ_j |w_j x_j|`:
//! `|out − exact| ≤ (3 · 2⁻¹⁸ + (3k + 64) · 2⁻²⁴) · P` (the split of `x`
//! and of group-scaled `w` to `2⁻¹⁸`, the dropped `w_lo · x_lo` term, and
//! f32 accumulation of up to `3k` products). Tested against an f64
//! reference ([`amx_prefill_matches_f64_reference`]); skipped with a
//! notice when the host has no AMX. Per-channel int8 with AMX-INT8 instead
//! runs the prefill on 24-bit fixed-point activations
//! (`kernels/x86_64_amx_int8.rs`, `k % 64 == 0`), checked against the
//! fixed-point bound of the decode GEMV ([`fixed_tol`]; 16-bit for the
//! AVX2 int4 decode).

use avblip_tensor::quant::{
    GEMV_MAX_M, Kernel, KernelKind, QMatrix, QuantScheme, TILE_PANEL, available_kernels, matmul_q_with,
};

/// Small deterministic RNG (xorshift64*) with a Box–Muller Gaussian.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f32 {
        let (u, v) = (self.uniform(), self.uniform());
        ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
    }
    fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.gauss()).collect()
    }
}

const SCHEMES: [QuantScheme; 9] = [
    QuantScheme::F32,
    QuantScheme::F16,
    QuantScheme::BF16,
    QuantScheme::Int8 { group: 0 },
    QuantScheme::Int8 { group: 16 },
    QuantScheme::Int8 { group: 64 },
    QuantScheme::Int4 { group: 0 },
    QuantScheme::Int4 { group: 32 },
    QuantScheme::Int4 { group: 64 },
];

fn groups(scheme: QuantScheme, k: usize) -> usize {
    match scheme {
        QuantScheme::Int8 { group } | QuantScheme::Int4 { group } if group > 0 => k / group,
        _ => 1,
    }
}

/// `Σ_j |w[r][j] · x[i][j]|` in f64, for the tolerance.
fn abs_dot(wf: &[f32], x: &[f32], k: usize, i: usize, r: usize) -> f64 {
    (0..k).map(|j| (wf[r * k + j] as f64 * x[i * k + j] as f64).abs()).sum()
}

/// Whether `kind` runs the prefill of `scheme` on AMX tiles (not bitwise
/// equal to the scalar twin, see the module docs).
fn tile_prefill(kind: KernelKind, scheme: QuantScheme) -> bool {
    kind == KernelKind::Amx && matches!(scheme, QuantScheme::Int8 { .. } | QuantScheme::Int4 { .. })
}

/// The AMX prefill error bound for reduction length `k` and `P = Σ|w x|`
/// (plus `|bias|`), see the module docs.
fn amx_tol(k: usize, p: f64) -> f64 {
    (3.0 * 2f64.powi(-18) + (3 * k + 64) as f64 * 2f64.powi(-24)) * p + 1e-30
}

/// `QMAX` of `kernels/fixed.rs`: the fixed-point decode GEMV's activation
/// steps (24-bit, `fx24` in the kernel name).
const FIXED_QMAX: f64 = ((1 << 23) - 1) as f64;
/// `QMAX16` of `kernels/fixed.rs`: the AVX2 int4 kernel's 16-bit steps (`fx16`).
const FIXED_QMAX16: f64 = ((1 << 15) - 1) as f64;

/// The `QMAX` of the fixed-point activations `kernel` runs the `m`-row
/// product of `scheme` on (`kernels/fixed.rs`; [`Kernel::matmul_name`]
/// tells the path), whose error bound is its own; `None` elsewhere.
fn fixed_qmax(kernel: Kernel, scheme: QuantScheme, m: usize, k: usize) -> Option<f64> {
    if m > GEMV_MAX_M && kernel.kind() == KernelKind::Amx {
        // The AMX-INT8 prefill (`x86_64-i8fx24-amx`) takes k % 64 == 0; other k run on the bf16 tiles.
        return (kernel.name(scheme).contains("fx24") && k > 0 && k.is_multiple_of(64)).then_some(FIXED_QMAX);
    }
    let name = kernel.matmul_name(scheme, m, k);
    if name.contains("fx24") {
        Some(FIXED_QMAX)
    } else if name.contains("fx16") {
        Some(FIXED_QMAX16)
    } else {
        None
    }
}

/// The fixed-point error bound: half an activation step (`max|x_i| / qmax`)
/// times `Σ_j |w_j|`, plus a few f32 roundings of `P = Σ_j |w_j x_j|`.
fn fixed_tol(qmax: f64, max_x: f64, l1_w: f64, p: f64) -> f64 {
    0.5 * max_x / qmax * l1_w * (1.0 + 1e-6) + 4.0 * f32::EPSILON as f64 * p + 1e-30
}

#[test]
fn every_kernel_matches_scalar_twin() {
    let kernels = available_kernels();
    assert!(kernels.contains(&KernelKind::Scalar));
    eprintln!("kernels on this host: {kernels:?}");
    let mut rng = Rng(0x5eed);
    let mut cases = 0;
    for scheme in SCHEMES {
        for k in [0usize, 1, 7, 15, 16, 17, 31, 32, 33, 63, 64, 100, 128, 192, 320] {
            if scheme.validate(k).is_err() {
                continue;
            }
            for n in [1usize, 3, 5, 17, 33] {
                let w = rng.vec(n * k);
                let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
                let wf = q.to_f32();
                for m in [1usize, 2, 3, 7, 64] {
                    let x = rng.vec(m * k);
                    let bias = rng.vec(n);
                    let bias = (n % 2 == 1).then_some(&bias[..]);
                    let mut want = vec![f32::NAN; m * n];
                    matmul_q_with(Kernel::scalar(), &x, &q, bias, &mut want, m);
                    // The scalar twin itself against the f64 definition.
                    for i in 0..m {
                        for r in 0..n {
                            let exact: f64 = (0..k).map(|j| wf[r * k + j] as f64 * x[i * k + j] as f64).sum::<f64>()
                                + bias.map_or(0.0, |b| b[r] as f64);
                            let tol = (k + 2 * groups(scheme, k) + 2) as f64
                                * f32::EPSILON as f64
                                * (abs_dot(&wf, &x, k, i, r) + bias.map_or(0.0, |b| b[r].abs() as f64))
                                + 1e-30;
                            let got = want[i * n + r] as f64;
                            assert!((got - exact).abs() <= tol, "scalar {scheme} m={m} n={n} k={k}: {got} vs {exact}");
                        }
                    }
                    for &kind in &kernels {
                        let kernel = Kernel::new(kind).unwrap();
                        let mut got = vec![f32::NAN; m * n];
                        matmul_q_with(kernel, &x, &q, bias, &mut got, m);
                        let name = kernel.name(scheme);
                        if let Some(qmax) = fixed_qmax(kernel, scheme, m, k) {
                            // Activations rounded to 24- or 16-bit fixed point per row,
                            // exact integer sums (`kernels/fixed.rs`): within half a step
                            // of each activation, times Σ|w|, of the exact f64 product.
                            for i in 0..m {
                                let max = x[i * k..(i + 1) * k].iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
                                for r in 0..n {
                                    let exact: f64 =
                                        (0..k).map(|j| wf[r * k + j] as f64 * x[i * k + j] as f64).sum::<f64>()
                                            + bias.map_or(0.0, |b| b[r] as f64);
                                    let l1: f64 = (0..k).map(|j| (wf[r * k + j] as f64).abs()).sum();
                                    let p = abs_dot(&wf, &x, k, i, r) + bias.map_or(0.0, |b| b[r].abs() as f64);
                                    let tol = fixed_tol(qmax, max, l1, p);
                                    let a = got[i * n + r] as f64;
                                    assert!(
                                        (a - exact).abs() <= tol,
                                        "{} {scheme} m={m} n={n} k={k} [{i},{r}]: {a} vs exact {exact} (tol {tol:e})",
                                        kernel.matmul_name(scheme, m, k)
                                    );
                                }
                            }
                            cases += 1;
                            continue;
                        }
                        if m > GEMV_MAX_M && tile_prefill(kind, scheme) {
                            for i in 0..m {
                                for r in 0..n {
                                    let exact: f64 =
                                        (0..k).map(|j| wf[r * k + j] as f64 * x[i * k + j] as f64).sum::<f64>()
                                            + bias.map_or(0.0, |b| b[r] as f64);
                                    let p = abs_dot(&wf, &x, k, i, r) + bias.map_or(0.0, |b| b[r].abs() as f64);
                                    let (a, tol) = (got[i * n + r] as f64, amx_tol(k, p));
                                    assert!(
                                        (a - exact).abs() <= tol,
                                        "{name} {scheme} m={m} n={n} k={k} [{i},{r}]: {a} vs exact {exact} (tol {tol:e})"
                                    );
                                }
                            }
                            cases += 1;
                            continue;
                        }
                        // Prefill is dequant + faer on every kernel but AVX2, which runs
                        // its own small-m GEMM (checked bit for bit against its twin in
                        // `kernels/mod.rs`) and is held to the GEMV's tolerance below.
                        if m > GEMV_MAX_M && kind != KernelKind::Avx2 {
                            let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(same, "{name} {scheme} m={m} n={n} k={k}: prefill not bit-identical");
                            continue;
                        }
                        for i in 0..m {
                            for r in 0..n {
                                let (a, b) = (got[i * n + r], want[i * n + r]);
                                let tol = (k + groups(scheme, k) + 2) as f64
                                    * f32::EPSILON as f64
                                    * (abs_dot(&wf, &x, k, i, r) + bias.map_or(0.0, |b| b[r].abs() as f64));
                                assert!(
                                    ((a - b) as f64).abs() <= tol,
                                    "{name} {scheme} m={m} n={n} k={k} [{i},{r}]: {a} vs scalar {b} (tol {tol:e})"
                                );
                            }
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    eprintln!("{cases} kernel-vs-scalar GEMV cases");
}

#[test]
fn zero_sizes() {
    for &kind in &available_kernels() {
        let kernel = Kernel::new(kind).unwrap();
        for scheme in SCHEMES {
            // n = 0: nothing to write.
            let q = QMatrix::quantize(&[], 0, 64, scheme).unwrap();
            let mut out: Vec<f32> = vec![];
            matmul_q_with(kernel, &[0.5; 64], &q, None, &mut out, 1);
            // m = 0.
            let q = QMatrix::quantize(&[1.0; 64 * 2], 2, 64, scheme).unwrap();
            matmul_q_with(kernel, &[], &q, None, &mut out, 0);
            // k = 0: out = bias.
            let q = QMatrix::quantize(&[], 3, 0, scheme).unwrap();
            let mut out = vec![f32::NAN; 2 * 3];
            matmul_q_with(kernel, &[], &q, Some(&[1.0, 2.0, 3.0]), &mut out, 2);
            assert_eq!(out, [1.0, 2.0, 3.0, 1.0, 2.0, 3.0], "{scheme} k=0");
        }
    }
}

/// Relative Frobenius error of the dequantized weights and of `W·x`.
fn rel_errors(scheme: QuantScheme, n: usize, k: usize, rng: &mut Rng) -> (f64, f64) {
    let w = rng.vec(n * k);
    let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
    let wf = q.to_f32();
    let rel = |a: &[f32], b: &[f32]| {
        let num: f64 = a.iter().zip(b).map(|(&a, &b)| ((a - b) as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|&b| (b as f64).powi(2)).sum();
        (num / den).sqrt()
    };
    let x = rng.vec(k);
    let mut y = vec![0.0; n];
    let mut y_ref = vec![0.0; n];
    matmul_q_with(Kernel::best(), &x, &q, None, &mut y, 1);
    let f = QMatrix::from_f32(&w, n, k);
    matmul_q_with(Kernel::scalar(), &x, &f, None, &mut y_ref, 1);
    (rel(&wf, &w), rel(&y, &y_ref))
}

#[test]
fn quantization_error_bounds() {
    let mut rng = Rng(42);
    let (n, k) = (256, 1024);
    for (scheme, bound) in [
        (QuantScheme::F16, 1e-3),
        (QuantScheme::BF16, 5e-3),
        (QuantScheme::Int8 { group: 0 }, 0.01),
        (QuantScheme::Int8 { group: 64 }, 0.01),
        (QuantScheme::Int4 { group: 32 }, 0.10),
        (QuantScheme::Int4 { group: 128 }, 0.12),
    ] {
        let (we, ye) = rel_errors(scheme, n, k, &mut rng);
        eprintln!("{scheme}: weight rel err {we:.5}, output rel err {ye:.5}");
        assert!(we < bound, "{scheme}: weight rel err {we} >= {bound}");
        assert!(ye < 1.5 * bound, "{scheme}: output rel err {ye} >= {}", 1.5 * bound);
    }
    let (we, _) = rel_errors(QuantScheme::F32, 8, 64, &mut rng);
    assert_eq!(we, 0.0);
}

#[test]
fn bitwise_identical_for_1_and_2_threads() {
    let mut rng = Rng(7);
    let (n, k) = (517, 256);
    let w = rng.vec(n * k);
    let bias = rng.vec(n);
    let pools: Vec<rayon::ThreadPool> =
        [1, 2].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    for scheme in SCHEMES {
        let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
        for &kind in &available_kernels() {
            let kernel = Kernel::new(kind).unwrap();
            for m in [1usize, 3, 64] {
                let x = rng.vec(m * k);
                let run = |pool: &rayon::ThreadPool| {
                    let mut out = vec![0.0f32; m * n];
                    pool.install(|| matmul_q_with(kernel, &x, &q, Some(&bias), &mut out, m));
                    out
                };
                let (a, b) = (run(&pools[0]), run(&pools[1]));
                assert!(
                    a.iter().zip(&b).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{} {scheme} m={m}: 1 vs 2 threads differ",
                    kernel.name(scheme)
                );
            }
        }
    }
}

#[test]
fn misaligned_view_matches_owned() {
    let mut rng = Rng(9);
    let (n, k) = (9, 128);
    let w = rng.vec(n * k);
    let x = rng.vec(k);
    for scheme in SCHEMES {
        let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
        let (d, s) = (q.data_bytes(), q.scale_bytes());
        let mut want = vec![0.0; n];
        matmul_q_with(Kernel::best(), &x, &q, None, &mut want, 1);
        // Put data and scales at odd addresses inside one buffer.
        let mut buf = vec![0u8; d.len() + s.len() + 2];
        buf[1..1 + d.len()].copy_from_slice(&d);
        buf[2 + d.len()..].copy_from_slice(&s);
        let v = QMatrix::from_bytes(scheme, n, k, &buf[1..1 + d.len()], &buf[2 + d.len()..]).unwrap();
        let mut got = vec![0.0; n];
        matmul_q_with(Kernel::best(), &x, &v, None, &mut got, 1);
        assert_eq!(got, want, "{scheme}");
    }
}

/// The AMX kernel, or `None` with a notice when the host lacks it.
fn amx_kernel(test: &str) -> Option<Kernel> {
    let k = Kernel::new(KernelKind::Amx);
    if k.is_none() {
        eprintln!("{test}: skipped, this host has no AMX-BF16 (or the OS did not grant the tile state)");
    }
    k
}

const INT_SCHEMES: [QuantScheme; 9] = [
    QuantScheme::Int8 { group: 0 },
    QuantScheme::Int8 { group: 16 },
    QuantScheme::Int8 { group: 64 },
    QuantScheme::Int8 { group: 128 },
    QuantScheme::Int4 { group: 0 },
    QuantScheme::Int4 { group: 32 },
    QuantScheme::Int4 { group: 64 },
    QuantScheme::Int4 { group: 128 },
    QuantScheme::Int4 { group: 256 },
];

/// Runs the AMX prefill at one shape against an f64 reference (bf16 tiles:
/// [`amx_tol`]; fixed point: [`fixed_tol`]); returns the largest `|error| / P`.
fn check_amx_shape(kernel: Kernel, scheme: QuantScheme, (m, n, k): (usize, usize, usize), rng: &mut Rng) -> f64 {
    let w = rng.vec(n * k);
    let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
    let wf = q.to_f32();
    // Activations with a few large outliers, like OPT's.
    let mut x = rng.vec(m * k);
    for v in x.iter_mut().step_by(97) {
        *v *= 40.0;
    }
    let bias = rng.vec(n);
    let bias = (n % 2 == 1).then_some(&bias[..]);
    let mut got = vec![f32::NAN; m * n];
    matmul_q_with(kernel, &x, &q, bias, &mut got, m);
    let name = kernel.name(scheme);
    // Per-channel int8 with AMX-INT8 runs in fixed point (its own, tighter bound).
    let fixed = fixed_qmax(kernel, scheme, m, k);
    let mut worst = 0.0f64;
    for i in 0..m {
        let xi = &x[i * k..(i + 1) * k];
        for r in 0..n {
            let wr = &wf[r * k..(r + 1) * k];
            let b = bias.map_or(0.0, |b| b[r] as f64);
            let exact: f64 = wr.iter().zip(xi).map(|(&w, &x)| w as f64 * x as f64).sum::<f64>() + b;
            let p: f64 = wr.iter().zip(xi).map(|(&w, &x)| (w as f64 * x as f64).abs()).sum::<f64>() + b.abs();
            let err = (got[i * n + r] as f64 - exact).abs();
            let tol = if let Some(qmax) = fixed {
                let max = xi.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
                fixed_tol(qmax, max, wr.iter().map(|&w| (w as f64).abs()).sum(), p)
            } else {
                amx_tol(k, p)
            };
            assert!(
                err <= tol,
                "{name} {scheme} m={m} n={n} k={k} [{i},{r}]: {} vs exact {exact} (err {err:e}, tol {tol:e})",
                got[i * n + r]
            );
            worst = worst.max(err / p.max(1e-30));
        }
    }
    worst
}

#[test]
fn amx_prefill_matches_f64_reference() {
    let Some(kernel) = amx_kernel("amx_prefill_matches_f64_reference") else { return };
    let mut rng = Rng(0xa3c5);
    let mut worst = 0.0f64;
    let mut cases = 0;
    for scheme in INT_SCHEMES {
        // k at and around tile (32), group and chunk (1024) boundaries.
        for k in [1usize, 16, 31, 32, 48, 64, 96, 128, 160, 256, 320, 1024, 1056, 2112] {
            if scheme.validate(k).is_err() {
                continue;
            }
            for (m, n) in [(9, 5), (17, 33), (31, 17), (33, 130), (100, 31), (64, 257)] {
                worst = worst.max(check_amx_shape(kernel, scheme, (m, n, k), &mut rng));
                cases += 1;
            }
        }
    }
    // Full-size shapes (m up to 300, k up to 10240), few output channels.
    for (scheme, (m, n, k)) in [
        (QuantScheme::Int8 { group: 0 }, (300, 40, 2560)),
        (QuantScheme::Int8 { group: 0 }, (300, 19, 10240)),
        (QuantScheme::Int8 { group: 128 }, (257, 33, 10240)),
        (QuantScheme::Int4 { group: 32 }, (300, 21, 10240)),
        (QuantScheme::Int4 { group: 0 }, (64, 160, 2560)),
    ] {
        worst = worst.max(check_amx_shape(kernel, scheme, (m, n, k), &mut rng));
        cases += 1;
    }
    eprintln!("{cases} AMX prefill shapes; worst |error| / Σ|w x| = {worst:.3e}");
}

#[test]
fn amx_prefill_bitwise_identical_for_1_and_2_threads() {
    let Some(kernel) = amx_kernel("amx_prefill_bitwise_identical_for_1_and_2_threads") else { return };
    let mut rng = Rng(11);
    // Several panels, a partial last panel, odd m, and two k chunks.
    let (n, k) = (3 * TILE_PANEL + 77, 1088);
    let w = rng.vec(n * k);
    let bias = rng.vec(n);
    let pools: Vec<rayon::ThreadPool> =
        [1, 2].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    for scheme in [QuantScheme::Int8 { group: 0 }, QuantScheme::Int8 { group: 64 }, QuantScheme::Int4 { group: 32 }] {
        let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
        for m in [9usize, 47, 300] {
            let x = rng.vec(m * k);
            let run = |pool: &rayon::ThreadPool| {
                let mut out = vec![0.0f32; m * n];
                pool.install(|| matmul_q_with(kernel, &x, &q, Some(&bias), &mut out, m));
                out
            };
            let (a, b) = (run(&pools[0]), run(&pools[1]));
            assert!(
                a.iter().zip(&b).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{} {scheme} m={m}: 1 vs 2 threads differ",
                kernel.name(scheme)
            );
            // And the same again (buffers reused across calls).
            assert!(run(&pools[1]).iter().zip(&a).all(|(a, b)| a.to_bits() == b.to_bits()), "{scheme} m={m}: rerun");
        }
    }
}
