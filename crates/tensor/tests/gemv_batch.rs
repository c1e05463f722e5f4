//! Batch invariance of the decode GEMV: row `i` of an `m`-row product
//! (`m <= GEMV_MAX_M`, e.g. `m` beams) is bit-identical to the product of
//! row `i` alone, for every kernel this host supports and every weight
//! format. The AVX-512 kernel groups up to six activation rows per pass over
//! the weights (and changes its weight-row blocking with the group size);
//! this pins that grouping to be invisible in the results, so a beam's
//! scores never depend on how many other beams are alive. One exception by
//! design: where `m` rows take another code path than one row, its rows are
//! compared with the same rows of the 8-row product instead. Per-channel
//! int8 on AVX-512 VNNI without AMX-INT8 computes up to 5 rows in fixed point
//! when `k % 64 == 0` (fused digits; else 2) and more rows on the f32 GEMV;
//! int4 with group 32 computes one row in fixed point. With AMX-INT8 every
//! int8 m runs in fixed point (VNNI for one row, tiles for more: the same
//! exact integers). `Kernel::gemv_name` says which path each `m` takes, and
//! the test follows it.

use avblip_tensor::ThreadPool;
use avblip_tensor::quant::{
    GEMV_MAX_M, Kernel, QMatrix, QProduct, QuantScheme, available_kernels, matmul_q_shared_with, matmul_q_with,
};

/// xorshift64* values in [-1, 1).
fn values(seed: u64, len: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        })
        .collect()
}

#[test]
fn rows_do_not_depend_on_the_batch() {
    let schemes = [
        QuantScheme::F32,
        QuantScheme::F16,
        QuantScheme::BF16,
        QuantScheme::Int8 { group: 0 },
        QuantScheme::Int8 { group: 32 },
        QuantScheme::Int4 { group: 0 },
        QuantScheme::Int4 { group: 32 },
    ];
    // n not a multiple of the row blocks (1, 2, 4); k with and without tails.
    let shapes = [(37usize, 64usize), (13, 96), (70, 320), (9, 2560)];
    let mut checked = 0;
    for kind in available_kernels() {
        let kernel = Kernel::new(kind).expect("available");
        for scheme in schemes {
            for (si, &(n, k)) in shapes.iter().enumerate() {
                if scheme.validate(k).is_err() {
                    continue;
                }
                let w = QMatrix::quantize(&values(si as u64, n * k), n, k, scheme).unwrap();
                let bias = values(100 + si as u64, n);
                let x = values(200 + si as u64, GEMV_MAX_M * k);
                let single: Vec<Vec<f32>> = (0..GEMV_MAX_M)
                    .map(|i| {
                        let mut y = vec![0.0; n];
                        matmul_q_with(kernel, &x[i * k..(i + 1) * k], &w, Some(&bias), &mut y, 1);
                        y
                    })
                    .collect();
                let product = |m: usize| {
                    let mut y = vec![0.0; m * n];
                    matmul_q_with(kernel, &x[..m * k], &w, Some(&bias), &mut y, m);
                    y
                };
                // Where `m` rows take another code path than one row (int8 on VNNI:
                // fixed point up to 5 rows when k % 64 == 0, else 2, then the f32
                // GEMV; int4-g32: fixed point for one row), its rows are compared
                // with the same rows of the largest batch, which takes the f32 GEMV,
                // instead of the row alone. So `gemv_name` must tell the path that ran.
                let full = product(GEMV_MAX_M);
                assert_eq!(kernel.gemv_name(scheme, GEMV_MAX_M, k), kernel.gemv_name(scheme, 7, k));
                for m in 2..=GEMV_MAX_M {
                    let y = product(m);
                    let same_path = kernel.gemv_name(scheme, m, k) == kernel.gemv_name(scheme, 1, k);
                    for i in 0..m {
                        let (got, want, what) = if !same_path {
                            (&y[i * n..(i + 1) * n], &full[i * n..(i + 1) * n], format!("m={GEMV_MAX_M}"))
                        } else {
                            (&y[i * n..(i + 1) * n], &single[i][..], "the row alone".to_string())
                        };
                        assert!(
                            got.iter().zip(want).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{} {scheme} n={n} k={k}: row {i} of m={m} differs from {what}",
                            kernel.decode_name(scheme)
                        );
                    }
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 0);
    println!("{checked} batched products checked bit for bit");
}

/// Per-channel int8 on AMX-INT8 runs every `m` in fixed point, and on VNNI
/// alone up to 512 rows (fused-digit GEMVs of 5 rows) when `k % 64 == 0`:
/// the product of `m > GEMV_MAX_M` rows computes the same exact integers as
/// the decode GEMV, so each row of a prompt's product is bit-identical to
/// that row decoded alone (a prompt's logits equal the ones its tokens would
/// get one at a time). `matmul_name` must say so. Skipped with a notice where
/// the prefill runs elsewhere.
#[test]
fn int8_prefill_rows_equal_decode_rows() {
    let scheme = QuantScheme::Int8 { group: 0 };
    let mut checked = 0;
    for kind in available_kernels() {
        let kernel = Kernel::new(kind).expect("available");
        // n with a partial 16-row group; k of one 64-step chunk and of
        // several, and from 3072 on (the dense kernel's other loop order,
        // with n large enough for tasks of several 16-row blocks).
        for (si, &(n, k)) in [(37usize, 64usize), (300, 640), (21, 2560), (600, 3072)].iter().enumerate() {
            let w = QMatrix::quantize(&values(300 + si as u64, n * k), n, k, scheme).unwrap();
            let bias = values(400 + si as u64, n);
            for m in [GEMV_MAX_M + 1, 16, 33, 70, 128, 300, 512] {
                if !kernel.matmul_name(scheme, m, k).contains("fx24") {
                    continue;
                }
                let x = values(500 + (si * 100 + m) as u64, m * k);
                let mut y = vec![0.0; m * n];
                matmul_q_with(kernel, &x, &w, Some(&bias), &mut y, m);
                for i in 0..m {
                    let mut one = vec![0.0; n];
                    matmul_q_with(kernel, &x[i * k..(i + 1) * k], &w, Some(&bias), &mut one, 1);
                    assert!(
                        y[i * n..(i + 1) * n].iter().zip(&one).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{} n={n} k={k}: row {i} of the {m}-row prefill differs from the row decoded alone",
                        kernel.matmul_name(scheme, m, k)
                    );
                }
                checked += 1;
            }
        }
    }
    if checked == 0 {
        eprintln!("int8_prefill_rows_equal_decode_rows: skipped, no fixed-point int8 prefill on this host");
    }
}

/// `matmul_q_shared` (one packing of `x` and one parallel pass over the
/// column blocks of several matrices, as for q, k and v: decode, and the
/// fused-digit chunks of prompts on VNNI) gives, bit for bit, the outputs
/// of separate `matmul_q` calls, on 1 and 2 threads; also where it falls
/// back to separate calls (prefill on faer or tiles, mixed schemes).
#[test]
fn shared_pass_equals_separate_products() {
    let schemes = [QuantScheme::F32, QuantScheme::F16, QuantScheme::Int8 { group: 0 }, QuantScheme::Int4 { group: 32 }];
    let pools = [ThreadPool::new(1).expect("pool"), ThreadPool::new(2).expect("pool")];
    let (ns, k) = ([37usize, 70, 9], 320usize);
    let mut checked = 0;
    for kind in available_kernels() {
        let kernel = Kernel::new(kind).expect("available");
        for (si, scheme) in schemes.into_iter().enumerate() {
            // The second set's last matrix has another scheme (the fallback).
            let other = if scheme == QuantScheme::F32 { QuantScheme::Int8 { group: 0 } } else { QuantScheme::F32 };
            for set_schemes in [[scheme, scheme, scheme], [scheme, scheme, other]] {
                let ws: Vec<QMatrix<'static>> = ns
                    .iter()
                    .zip(set_schemes)
                    .enumerate()
                    .map(|(j, (&n, sc))| {
                        QMatrix::quantize(&values((600 + si * 10 + j) as u64, n * k), n, k, sc).unwrap()
                    })
                    .collect();
                let biases: Vec<Vec<f32>> = ns.iter().enumerate().map(|(j, &n)| values(700 + j as u64, n)).collect();
                // The first matrix has no bias.
                let bias = |j: usize| (j > 0).then(|| &biases[j][..]);
                for m in [1usize, 2, 5, GEMV_MAX_M, GEMV_MAX_M + 3, 33, 140, 520] {
                    let x = values((800 + m) as u64, m * k);
                    let want: Vec<Vec<f32>> = ws
                        .iter()
                        .enumerate()
                        .map(|(j, w)| {
                            let mut y = vec![0.0; m * w.n()];
                            matmul_q_with(kernel, &x, w, bias(j), &mut y, m);
                            y
                        })
                        .collect();
                    for (threads, pool) in [1, 2].iter().zip(&pools) {
                        let mut got: Vec<Vec<f32>> = ws.iter().map(|w| vec![f32::NAN; m * w.n()]).collect();
                        let mut products: Vec<QProduct<'_, '_>> = got
                            .iter_mut()
                            .enumerate()
                            .map(|(j, y)| QProduct { w: &ws[j], bias: bias(j), out: y })
                            .collect();
                        pool.install(|| matmul_q_shared_with(kernel, &x, m, &mut products));
                        for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                            assert!(
                                g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits()),
                                "{} {:?} m={m} matrix {j} (n = {}), {threads} threads: shared pass differs",
                                kernel.decode_name(scheme),
                                set_schemes,
                                ns[j]
                            );
                        }
                        checked += 1;
                    }
                }
            }
        }
    }
    assert!(checked > 0);
    println!("{checked} shared passes checked bit for bit");
}

/// A NaN or an infinity in one activation row reaches that row's outputs
/// and no other, whatever the path (the fixed-point packings decline
/// non-finite rows, and the call falls back to the f32 code): decode,
/// beams, the fused-digit chunks of short products and the prefill GEMM.
#[test]
fn non_finite_activations_stay_in_their_row() {
    let schemes = [QuantScheme::F32, QuantScheme::Int8 { group: 0 }, QuantScheme::Int4 { group: 32 }];
    let (n, k) = (37usize, 128usize);
    let mut checked = 0;
    for kind in available_kernels() {
        let kernel = Kernel::new(kind).expect("available");
        for scheme in schemes {
            let w = QMatrix::quantize(&values(700, n * k), n, k, scheme).unwrap();
            for m in [1usize, 2, 5, GEMV_MAX_M + 1, 33, 140, 520] {
                for bad in [f32::NAN, f32::INFINITY] {
                    let mut x = values(800 + m as u64, m * k);
                    let row = m / 2;
                    x[row * k + 3] = bad;
                    let mut y = vec![0.0f32; m * n];
                    matmul_q_with(kernel, &x, &w, None, &mut y, m);
                    let name = kernel.matmul_name(scheme, m, k);
                    for i in 0..m {
                        let r = &y[i * n..(i + 1) * n];
                        if i == row {
                            assert!(
                                r.iter().all(|v| !v.is_finite()),
                                "{name} {scheme} m={m}: row {i} with {bad} gave a finite output"
                            );
                        } else {
                            assert!(
                                r.iter().all(|v| v.is_finite()),
                                "{name} {scheme} m={m}: {bad} in row {row} reached row {i}"
                            );
                        }
                    }
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 0);
}
