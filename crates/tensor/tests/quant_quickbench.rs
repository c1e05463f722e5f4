//! Quick, rten-style benchmark of the quantized GEMV (ignored by default).
//!
//! `cargo test -p avblip-tensor --release --test quant_quickbench -- --ignored --nocapture`
//!
//! Prints, per kernel and scheme, weight GB/s for (a) a cache-resident
//! matrix on one thread (compute ceiling of the kernel) and (b) a
//! DRAM-sized matrix on two threads, next to a STREAM-triad measured in
//! the same run on the same two threads (the roofline to compare with).
//! Best of several runs, to be robust against other load on the machine.

use std::time::Instant;

use avblip_tensor::quant::{Kernel, QMatrix, QuantScheme, available_kernels, matmul_q_with};
use rayon::prelude::*;

/// The formats the GEMV quickbenches run (`QB_SCHEMES=int8,int4-g32` picks some).
const SCHEMES: [QuantScheme; 7] = [
    QuantScheme::F32,
    QuantScheme::F16,
    QuantScheme::BF16,
    QuantScheme::Int8 { group: 0 },
    QuantScheme::Int8 { group: 128 },
    QuantScheme::Int4 { group: 32 },
    QuantScheme::Int4 { group: 128 },
];

/// Whether `QB_SCHEMES` (comma-separated names, e.g. `int8,int4-g32`) selects
/// `scheme`; all of [`SCHEMES`] without it.
fn wanted(scheme: QuantScheme) -> bool {
    std::env::var("QB_SCHEMES").map_or(true, |f| f.split(',').any(|f| f == scheme.name()))
}

fn best_secs(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Process CPU time (user + system) from `/proc/self/stat`, in seconds
/// (Linux, 100 ticks/s). Lets the benches report bandwidth per CPU-second
/// of our two threads, which other load on the machine does not dilute.
fn cpu_secs() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, a)| a);
    let f: Vec<f64> = after.split_whitespace().map(|v| v.parse().unwrap_or(0.0)).collect();
    // Fields after the command: state is [0], utime [11], stime [12].
    if f.len() > 12 { (f[11] + f[12]) / 100.0 } else { f64::NAN }
}

/// (best wall seconds, best CPU seconds / threads) over `reps` runs.
fn best_wall_cpu(reps: usize, threads: f64, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let (mut wall, mut cpu) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..reps {
        let (t, c) = (Instant::now(), cpu_secs());
        f();
        wall = wall.min(t.elapsed().as_secs_f64());
        cpu = cpu.min((cpu_secs() - c) / threads);
    }
    (wall, cpu)
}

fn random(len: usize) -> Vec<f32> {
    let mut s = 0x1234_5678_9abc_def1u64;
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// STREAM triad `a = b + s·c` over `len` f32, GB/s counting 3 arrays
/// (STREAM convention, no write-allocate).
fn triad_gbs(pool: &rayon::ThreadPool, len: usize) -> f64 {
    let (b, c) = (random(len), random(len));
    let mut a = vec![0.0f32; len];
    let secs = best_secs(10, || {
        pool.install(|| {
            a.par_chunks_mut(1 << 16).zip(b.par_chunks(1 << 16)).zip(c.par_chunks(1 << 16)).for_each(|((a, b), c)| {
                for i in 0..a.len() {
                    a[i] = b[i] + 3.0 * c[i];
                }
            })
        })
    });
    std::hint::black_box(&a);
    (3 * 4 * len) as f64 / secs / 1e9
}

#[test]
#[ignore]
fn quickbench_gemv() {
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let triad = triad_gbs(&two, 1 << 26);
    println!("STREAM triad, 2 threads: {triad:.1} GB/s");
    let small = (256, 2560); // ≤ 2.6 MB: L2/L3 resident
    let big = (10240, 2560); // fc1: 26–105 MB: DRAM
    let (ws, wb) = (random(small.0 * small.1), random(big.0 * big.1));
    let x = random(big.1);
    for kind in available_kernels() {
        let kernel = Kernel::new(kind).unwrap();
        for scheme in SCHEMES.into_iter().filter(|&s| wanted(s)) {
            let run = |pool: &rayon::ThreadPool, w: &[f32], (n, k): (usize, usize), reps| {
                let q = QMatrix::quantize(w, n, k, scheme).unwrap();
                let mut out = vec![0.0f32; n];
                let secs = best_secs(reps, || pool.install(|| matmul_q_with(kernel, &x[..k], &q, None, &mut out, 1)));
                q.weight_bytes() as f64 / secs / 1e9
            };
            let cache = run(&one, &ws, small, 200);
            let dram = run(&two, &wb, big, 20);
            println!(
                "{:<24} {:<10} 1T cache-resident {cache:6.1} GB/s | 2T fc1 {dram:5.1} GB/s = {:3.0}% of triad",
                kernel.name(scheme),
                scheme.name(),
                100.0 * dram / triad
            );
        }
    }
}

/// Prefill GFLOP/s per scheme with the best kernel, next to faer's own
/// parallel f32 GEMM on the whole matrix (the f32 baseline).
#[test]
#[ignore]
fn quickbench_prefill() {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, MatMut, MatRef, Par};
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let kernel = Kernel::best();
    for (m, n, k) in [(64, 2560, 2560), (300, 2560, 2560), (64, 10240, 2560), (32, 3072, 768), (8, 2560, 2560)] {
        let w = random(n * k);
        let x = random(m * k);
        let mut out = vec![0.0f32; m * n];
        let flops = (2 * m * n * k) as f64;
        let secs = best_secs(5, || {
            two.install(|| {
                let xm = MatRef::from_row_major_slice(&x, m, k);
                let wm = MatRef::from_row_major_slice(&w, n, k);
                let om = MatMut::from_row_major_slice_mut(&mut out, m, n);
                matmul(om, Accum::Replace, xm, wm.transpose(), 1.0f32, Par::rayon(2));
            })
        });
        println!("{m}x{n}x{k} faer-f32 whole matrix Par::rayon(2): {:6.1} GFLOP/s", flops / secs / 1e9);
        for scheme in [
            QuantScheme::F32,
            QuantScheme::F16,
            QuantScheme::BF16,
            QuantScheme::Int8 { group: 0 },
            QuantScheme::Int4 { group: 32 },
        ] {
            let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
            let secs = best_secs(5, || two.install(|| matmul_q_with(kernel, &x, &q, None, &mut out, m)));
            println!("{m}x{n}x{k} {:<24} {:6.1} GFLOP/s", kernel.name(scheme), flops / secs / 1e9);
        }
    }
}

/// GFLOP/s for small m (beam search decode), where the GEMV path and the
/// dequant + GEMM path compete.
#[test]
#[ignore]
fn quickbench_small_m() {
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let kernel = Kernel::best();
    let (n, k) = (2560, 2560);
    let w = random(n * k);
    for scheme in [QuantScheme::F32, QuantScheme::F16, QuantScheme::Int8 { group: 0 }, QuantScheme::Int4 { group: 32 }]
    {
        let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
        let mut line = format!("{:<24}", kernel.name(scheme));
        for m in [1usize, 2, 4, 6, 8, 12, 16, 24] {
            let x = random(m * k);
            let mut out = vec![0.0f32; m * n];
            let secs = best_secs(10, || two.install(|| matmul_q_with(kernel, &x, &q, None, &mut out, m)));
            line += &format!(" m={m}: {:5.1}", (2 * m * n * k) as f64 / secs / 1e9);
        }
        println!("{line} GFLOP/s");
    }
}

/// Decode bandwidth from DRAM: like a real model, GEMV over many distinct
/// matrices (~1.5 GB of weights in total, far beyond any cache), each a
/// zero-copy view into one big byte buffer as it would be in an mmap, at
/// OPT-2.7B's three decode shapes. `QB_M=5` runs 5 activation rows (beams)
/// instead of 1.
#[test]
#[ignore]
fn quickbench_dram() {
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let triad = triad_gbs(&two, 1 << 27);
    let triad_cpu = {
        let len = 1usize << 27;
        let (b, c) = (random(len), random(len));
        let mut a = vec![0.0f32; len];
        // 10 passes per run: long enough for the 10 ms CPU-time ticks.
        let (_, cpu) = best_wall_cpu(3, 2.0, || {
            for _ in 0..10 {
                two.install(|| {
                    a.par_chunks_mut(1 << 16).zip(b.par_chunks(1 << 16)).zip(c.par_chunks(1 << 16)).for_each(
                        |((a, b), c)| {
                            for i in 0..a.len() {
                                a[i] = b[i] + 3.0 * c[i];
                            }
                        },
                    )
                })
            }
        });
        (10 * 3 * 4 * len) as f64 / cpu / 1e9
    };
    println!("STREAM triad (2 threads, 3 x 512 MiB): {triad:.1} GB/s wall, {triad_cpu:.1} GB/s per CPU-time");
    let kernel = Kernel::best();
    // OPT-2.7B's decode shapes: q/k/v/out_proj, fc1, fc2.
    for (label, n, k) in [("attn", 2560, 2560), ("fc1", 10240, 2560), ("fc2", 2560, 10240)] {
        let w = random(n * k);
        let m: usize = std::env::var("QB_M").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
        let x = random(m * k);
        for scheme in SCHEMES.into_iter().filter(|&s| wanted(s)) {
            let q = QMatrix::quantize(&w, n, k, scheme).unwrap();
            let (d, s) = (q.data_bytes(), q.scale_bytes());
            let per = (d.len() + s.len()).next_multiple_of(64);
            let copies = (1_000_000_000 / per).max(2);
            let mut buf = vec![0u32; per * copies / 4]; // 4-byte aligned
            let bytes: &mut [u8] = bytemuck_bytes(&mut buf);
            for c in 0..copies {
                bytes[c * per..c * per + d.len()].copy_from_slice(&d);
                bytes[c * per + d.len()..c * per + d.len() + s.len()].copy_from_slice(&s);
            }
            let bytes: &[u8] = bytes;
            let views: Vec<QMatrix> = (0..copies)
                .map(|c| {
                    let (dd, ss) = bytes[c * per..].split_at(d.len());
                    QMatrix::from_bytes(scheme, n, k, dd, &ss[..s.len()]).unwrap()
                })
                .collect();
            assert!(views.iter().all(|v| v.is_borrowed()));
            let mut out = vec![0.0f32; m * n];
            // 10 passes over ~1 GB per run: long enough for the CPU-time ticks.
            let (secs, cpu) = best_wall_cpu(3, 2.0, || {
                for _ in 0..10 {
                    two.install(|| {
                        for v in &views {
                            matmul_q_with(kernel, &x, v, None, &mut out, m);
                        }
                    })
                }
            });
            let bytes = (10 * copies * q.weight_bytes()) as f64;
            let (gbs, gbs_cpu) = (bytes / secs / 1e9, bytes / cpu / 1e9);
            println!(
                "{:<24} {:<10} {copies:3} x {label:<4} {n}x{k}: wall {gbs:5.1} GB/s ({:3.0}% of triad) | per CPU-time {gbs_cpu:5.1} GB/s ({:3.0}% of triad, {:3.0}% of 27.5)",
                kernel.decode_name(scheme),
                scheme.name(),
                100.0 * gbs / triad,
                100.0 * gbs_cpu / triad_cpu,
                100.0 * gbs_cpu / 27.5
            );
        }
    }
}

/// `&mut [u32]` as bytes (test helper; no `unsafe` here).
fn bytemuck_bytes(v: &mut [u32]) -> &mut [u8] {
    bytemuck::cast_slice_mut(v)
}
