//! f32 kernels at the shapes the models run: OPT-2.7B decode (m = 1) and
//! prefill (m = 64, 300) projections through faer, the Q-former's 768/3072
//! layers over 32 queries, fused attention for the Q-former cross-attention
//! (32 queries × 100 frames) and for OPT-2.7B decode over a 300-token cache.
//! Each benchmark id starts with the kernel name. Quantized kernels: benches/quant.rs.
//!
//! `cargo bench --bench kernels` (2-thread pool, small sample sizes).

mod common;
use common::random;

use std::hint::black_box;
use std::time::Duration;

use avblip_tensor::ThreadPool;
use avblip_tensor::attention::{AttnDims, Mask, attention};
use avblip_tensor::matmul::linear;
use avblip_tensor::ops::{gelu, layer_norm, log_softmax};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};

fn bench_linear(c: &mut Criterion) {
    let pool = ThreadPool::new(2).unwrap();
    let mut g = c.benchmark_group("faer-f32-linear");
    g.sample_size(10).measurement_time(Duration::from_secs(3));
    // (m, n, k): OPT-2.7B decode and prefill, Q-former layers over 32 queries.
    for &(m, n, k) in &[
        (1, 2560, 2560),
        (1, 10240, 2560),
        (64, 2560, 2560),
        (300, 2560, 2560),
        (32, 768, 768),
        (32, 3072, 768),
        (100, 768, 1024),
    ] {
        let (x, w, b) = (random(m * k, 1), random(n * k, 2), random(n, 3));
        let mut y = vec![0.0; m * n];
        g.throughput(if m == 1 {
            Throughput::Bytes((n * k * 4) as u64)
        } else {
            Throughput::Elements((2 * m * n * k) as u64)
        });
        g.bench_with_input(BenchmarkId::from_parameter(format!("{m}x{n}x{k}")), &(), |bch, _| {
            bch.iter(|| pool.install(|| linear(black_box(&x), m, k, &w, Some(&b), n, &mut y)))
        });
    }
    g.finish();
}

fn bench_attention(c: &mut Criterion) {
    let pool = ThreadPool::new(2).unwrap();
    let mut g = c.benchmark_group("fused-attention-f32");
    g.sample_size(10).measurement_time(Duration::from_secs(3));
    // Q-former cross-attention: 32 queries over 100 frames, 12 heads × 64.
    // OPT-2.7B decode: 1 query (and 5 beams' worth) over 300 cached keys, 32 heads × 80.
    // OPT-2.7B prefill: 64 and 300 prompt tokens (one layer), causal.
    for &(lq, lk, heads, d, causal) in
        &[(32, 100, 12, 64, false), (1, 300, 32, 80, true), (64, 64, 32, 80, true), (300, 300, 32, 80, true)]
    {
        let w = heads * d;
        let (q, k, v) = (random(lq * w, 4), random(lk * w, 5), random(lk * w, 6));
        let mut out = vec![0.0; lq * w];
        let dims = AttnDims { lq, lk, heads, head_dim: d };
        let mask = Mask { causal_past: causal.then(|| lk - lq), key_bias: None };
        g.throughput(Throughput::Elements((4 * lq * lk * w) as u64));
        g.bench_with_input(BenchmarkId::from_parameter(format!("q{lq}-k{lk}-h{heads}x{d}")), &(), |bch, _| {
            bch.iter(|| pool.install(|| attention(black_box(&q), &k, &v, dims, 0.125, mask, &mut out)))
        });
    }
    g.finish();
}

fn bench_rowwise(c: &mut Criterion) {
    let pool = ThreadPool::new(2).unwrap();
    let mut g = c.benchmark_group("rowwise-f32");
    g.sample_size(10).measurement_time(Duration::from_secs(2));
    let x = random(300 * 2560, 7);
    let (gm, bt) = (random(2560, 8), random(2560, 9));
    g.bench_function("layer_norm-300x2560", |b| {
        b.iter(|| {
            let mut y = x.clone();
            pool.install(|| layer_norm(&mut y, 2560, Some(&gm), Some(&bt), 1e-5))
        })
    });
    let h = random(32 * 3072, 10);
    g.bench_function("gelu-32x3072", |b| {
        b.iter(|| {
            let mut y = h.clone();
            pool.install(|| gelu(&mut y))
        })
    });
    let logits = random(5 * 50272, 11);
    g.bench_function("log_softmax-5x50272", |b| {
        b.iter(|| {
            let mut y = logits.clone();
            log_softmax(&mut y, 50272)
        })
    });
    g.finish();
}

/// The whole BLIP-2 Q-former (12 layers, 768 wide, cross-attention every other
/// layer) over one 100-frame clip of 1024-d features, with random weights.
fn bench_qformer(c: &mut Criterion) {
    use avblip_loader::{Checkpoint, VarBuilder};
    use avblip_model::nn::{QUANT_KEY, SCALES_SUFFIX};
    use avblip_model::qformer::{QFormer, QFormerConfig};
    use avblip_tensor::quant::{QMatrix, QuantScheme};
    use safetensors::Dtype;
    let cfg: QFormerConfig = serde_json::from_value(serde_json::json!({"encoder_hidden_size": 1024})).unwrap();
    let (h, f, e) = (cfg.hidden_size, cfg.intermediate_size, cfg.encoder_hidden_size);
    // f32 weights as stored by transformers, and the same quantized to int8 per
    // channel as `avblip quantize --to int8` stores them (packed data,
    // `{name}_scales`, `quant:{name}` metadata).
    for scheme in [QuantScheme::F32, QuantScheme::Int8 { group: 0 }] {
        let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut meta = std::collections::HashMap::new();
        let mut add = |name: String, shape: Vec<usize>, seed: u64| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = random(n, seed).iter().map(|x| x * 0.05).collect();
            if shape.len() == 2 && scheme != QuantScheme::F32 {
                let q = QMatrix::quantize(&v, shape[0], shape[1], scheme).unwrap();
                tensors.push((name.clone(), Dtype::I8, shape.clone(), q.data_bytes()));
                tensors.push((format!("{name}{SCALES_SUFFIX}"), Dtype::F32, vec![shape[0], 1], q.scale_bytes()));
                meta.insert(format!("{QUANT_KEY}{name}"), scheme.name());
            } else {
                tensors.push((name, Dtype::F32, shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()));
            }
        };
        add("layernorm.weight".into(), vec![h], 1);
        add("layernorm.bias".into(), vec![h], 2);
        for i in 0..cfg.num_hidden_layers {
            let l = format!("encoder.layer.{i}");
            let mut blocks = vec![("attention", h)];
            if i % cfg.cross_attention_frequency == 0 {
                blocks.push(("crossattention", e));
            }
            for (b, kv) in blocks {
                for (p, inp) in [("query", h), ("key", kv), ("value", kv)] {
                    add(format!("{l}.{b}.attention.{p}.weight"), vec![h, inp], 3);
                    add(format!("{l}.{b}.attention.{p}.bias"), vec![h], 4);
                }
                add(format!("{l}.{b}.output.dense.weight"), vec![h, h], 5);
                add(format!("{l}.{b}.output.dense.bias"), vec![h], 6);
                add(format!("{l}.{b}.output.LayerNorm.weight"), vec![h], 7);
                add(format!("{l}.{b}.output.LayerNorm.bias"), vec![h], 8);
            }
            add(format!("{l}.intermediate_query.dense.weight"), vec![f, h], 9);
            add(format!("{l}.intermediate_query.dense.bias"), vec![f], 10);
            add(format!("{l}.output_query.dense.weight"), vec![h, f], 11);
            add(format!("{l}.output_query.dense.bias"), vec![h], 12);
            add(format!("{l}.output_query.LayerNorm.weight"), vec![h], 13);
            add(format!("{l}.output_query.LayerNorm.bias"), vec![h], 14);
        }
        let path =
            std::env::temp_dir().join(format!("avblip-bench-qformer-{}-{scheme}.safetensors", std::process::id()));
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
            .iter()
            .map(|(n, dt, sh, b)| (n.clone(), safetensors::tensor::TensorView::new(*dt, sh.clone(), b).unwrap()))
            .collect();
        safetensors::serialize_to_file(views, Some(meta), &path).unwrap();
        let ck = Checkpoint::open(&path).unwrap();
        let qf = QFormer::load(cfg.clone(), &VarBuilder::new(&ck, "")).unwrap();
        let (queries, frames) = (random(32 * h, 20), random(100 * e, 21));
        let pool = ThreadPool::new(2).unwrap();
        // The query-side products (32 rows) name the path; the 100-frame k/v run the same one.
        let kernel = avblip_tensor::quant::selected_kernel().unwrap().matmul_name(scheme, 32, h);
        let mut g = c.benchmark_group(format!("qformer-{scheme}"));
        g.sample_size(10).measurement_time(Duration::from_secs(5));
        g.bench_function(format!("{kernel}/blip2-12x768-q32-s100x1024"), |b| {
            b.iter(|| pool.install(|| black_box(qf.forward(&queries, 32, &frames, 100))))
        });
        g.finish();
        let _ = std::fs::remove_file(&path);
    }
}

criterion_group!(benches, bench_linear, bench_attention, bench_rowwise, bench_qformer);
criterion_main!(benches);
