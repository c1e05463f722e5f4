//! Quantized matmul at the real model shapes, on a 2-thread pool.
//!
//! Run: `cargo bench --bench quant` (filter like `cargo bench --bench quant -- decode`).
//! `AVBLIP_KERNEL=scalar|avx2|avx512|amx` forces a kernel; the benchmark id
//! starts with the kernel name that ran (e.g. `x86_64-i8f32-avx512`).
//! `prefill` also runs the `avx512` kernel next to `amx` when `amx` is
//! selected (int schemes only: float prefill is the same code in both), so
//! one run compares the tile GEMM with dequant + faer.
//!
//! * `decode`: OPT-2.7B GEMV (`m = 1`), `Throughput::Bytes(weight bytes)`,
//!   so criterion prints the achieved weight bandwidth.
//! * `beams`: the same GEMV for 5 activation rows (5-beam search), also
//!   as weight bandwidth.
//! * `prefill` (OPT, `m = 64, 300`) and `qformer` (`m = 32`):
//!   `Throughput::Elements(2·m·n·k)`, so "elem/s" reads as FLOP/s.

mod common;
use common::random;

use std::hint::black_box;
use std::time::Duration;

use avblip_tensor::ThreadPool;
use avblip_tensor::quant::{Kernel, KernelKind, QMatrix, QuantScheme, matmul_q_with, selected_kernel};
use criterion::{BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main};

/// Whether criterion's name filter can select `group`: a free argument that
/// names one of our groups restricts the run to those groups, so the large
/// matrices of the others are not even built. Any other argument (or none)
/// keeps everything.
fn wanted(group: &str) -> bool {
    const GROUPS: [&str; 4] = ["decode", "beams", "prefill", "qformer"];
    let filters: Vec<String> =
        std::env::args().skip(1).filter(|a| !a.starts_with('-') && GROUPS.iter().any(|g| a.contains(g))).collect();
    filters.is_empty() || filters.iter().any(|f| f.contains(group))
}

fn pool() -> ThreadPool {
    ThreadPool::new(2).expect("2-thread pool")
}

/// Benchmarks `out[m, n] = x · Wᵀ` for every scheme at one shape, with
/// the selected kernel (and `extra` kernels where their code path differs).
fn bench_shape(
    c: &mut Criterion,
    pool: &ThreadPool,
    group_name: &str,
    schemes: &[QuantScheme],
    (m, n, k): (usize, usize, usize),
    bytes_throughput: bool,
    extra: &[Kernel],
) {
    if !wanted(group_name) {
        return;
    }
    let selected = selected_kernel().unwrap_or_else(|e| panic!("{e}"));
    let kernels: Vec<Kernel> = std::iter::once(selected).chain(extra.iter().copied()).collect();
    let w = random(n * k, (n * k) as u64);
    let x = random(m * k, 1);
    let mut out = vec![0.0f32; m * n];
    let mut group = c.benchmark_group(group_name);
    if m * n * k > 64 * 2560 * 2560 {
        group.sampling_mode(SamplingMode::Flat);
    }
    for &scheme in schemes {
        let q = match scheme {
            QuantScheme::F32 => QMatrix::from_f32(&w, n, k),
            s => QMatrix::quantize(&w, n, k, s).expect("quantize"),
        };
        let mut seen = Vec::new();
        for &kernel in &kernels {
            // The decode GEMV (m <= 8) and the prefill path can be different code.
            let name = kernel.matmul_name(scheme, m, k);
            if seen.contains(&name) {
                continue; // same code path as a kernel already run
            }
            seen.push(name);
            println!("{group_name} {scheme} m={m} n={n} k={k}: kernel {name}, {} weight bytes", q.weight_bytes());
            group.throughput(if bytes_throughput {
                Throughput::Bytes(q.weight_bytes() as u64)
            } else {
                Throughput::Elements((2 * m * n * k) as u64)
            });
            group.bench_function(BenchmarkId::new(name, format!("{scheme}/{m}x{n}x{k}")), |b| {
                b.iter(|| pool.install(|| matmul_q_with(kernel, black_box(&x), &q, None, &mut out, m)))
            });
        }
    }
    group.finish();
}

const DECODE_SCHEMES: [QuantScheme; 7] = [
    QuantScheme::F32,
    QuantScheme::F16,
    QuantScheme::BF16,
    QuantScheme::Int8 { group: 0 },
    QuantScheme::Int8 { group: 128 },
    QuantScheme::Int4 { group: 32 },
    QuantScheme::Int4 { group: 128 },
];

const PREFILL_SCHEMES: [QuantScheme; 6] = [
    QuantScheme::F32,
    QuantScheme::F16,
    QuantScheme::BF16,
    QuantScheme::Int8 { group: 0 },
    QuantScheme::Int8 { group: 128 },
    QuantScheme::Int4 { group: 32 },
];

/// Kernels run next to the selected one in `prefill`: `avx512` (dequant +
/// faer) when the selected kernel is `amx`, to compare in one run.
fn prefill_extra() -> Vec<Kernel> {
    let selected = selected_kernel().unwrap_or_else(|e| panic!("{e}"));
    if selected.kind() == KernelKind::Amx { Kernel::new(KernelKind::Avx512).into_iter().collect() } else { vec![] }
}

/// OPT-2.7B decode: q/k/v/o 2560², fc1 10240×2560, fc2 2560×10240, lm_head.
fn decode(c: &mut Criterion) {
    let pool = pool();
    for (n, k) in [(2560, 2560), (10240, 2560), (2560, 10240), (50272, 2560)] {
        bench_shape(c, &pool, "decode", &DECODE_SCHEMES, (1, n, k), true, &[]);
    }
}

/// OPT-2.7B 5-beam decode: the decode shapes with 5 activation rows.
fn beams(c: &mut Criterion) {
    let pool = pool();
    for (n, k) in [(2560, 2560), (10240, 2560), (2560, 10240)] {
        bench_shape(c, &pool, "beams", &DECODE_SCHEMES, (5, n, k), true, &[]);
    }
}

/// OPT-2.7B prefill at 64 and 300 tokens: q/k/v/o, fc1, fc2.
fn prefill(c: &mut Criterion) {
    let pool = pool();
    let extra = prefill_extra();
    for m in [64, 300] {
        for (n, k) in [(2560, 2560), (10240, 2560), (2560, 10240)] {
            bench_shape(c, &pool, "prefill", &PREFILL_SCHEMES, (m, n, k), false, &extra);
        }
    }
}

/// Q-former (BERT-base sized) layers over 32 query tokens.
fn qformer(c: &mut Criterion) {
    let pool = pool();
    for (n, k) in [(768, 768), (3072, 768)] {
        bench_shape(c, &pool, "qformer", &PREFILL_SCHEMES, (32, n, k), false, &[]);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    targets = decode, beams, prefill, qformer
}
criterion_main!(benches);
