//! Kernel benchmarks at the policy's real shapes: GEMM GFLOPS (criterion reports FLOP/s as
//! "elem/s"), attention time, and the per-dispatch overhead of a replayed graph.
//!
//! Runs on the adapter the engine picks (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME`, or
//! `WORLDTOKENS_BENCH_SOFTWARE=1` for the software adapter). Results: docs/BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::time::Duration;
use worldtokens::engine::kernels::{self, Activation, Attention, Epilogue, Mask};
use worldtokens::engine::{DType, DeviceOptions, Engine, Graph};

fn engine() -> Engine {
    let software = std::env::var("WORLDTOKENS_BENCH_SOFTWARE").is_ok_and(|v| v != "0");
    let e = Engine::new(&DeviceOptions { software, ..Default::default() }).unwrap_or_else(|e| panic!("{e}"));
    eprintln!("adapter: {}  tuning: {:?}", e.gpu.describe(), e.tuning);
    e
}

fn pseudo_random(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f32 / u32::MAX as f32 - 0.5) * 0.1
        })
        .collect()
}

/// (label, M, K, N): the GEMMs that dominate each part of the policy.
const GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("vision qkv", 512, 1024, 3072),
    ("vision fc1", 512, 1024, 4096),
    ("text q/o", 170, 2048, 2048),
    ("text gate/up", 170, 2048, 6144),
    ("adapter", 256, 2048, 2048),
    ("head ffn", 41, 768, 3072),
];

fn gemm_graph(e: &Engine, m: usize, k: usize, n: usize, dtype: DType) -> Graph {
    let x = e.upload("x", &[m, k], &pseudo_random(m * k, 1)).unwrap();
    let w = e.upload_weight("w", &[n, k], dtype, &pseudo_random(n * k, 2)).unwrap();
    let b = e.upload("b", &[n], &pseudo_random(n, 3)).unwrap();
    let y = e.zeros("y", &[m, n]).unwrap();
    let mut rec = e.recorder();
    kernels::linear(&mut rec, &x, &w, Some(&b), &y, Epilogue::act(Activation::GeluTanh)).unwrap();
    rec.finish().unwrap()
}

fn gemm(c: &mut Criterion) {
    let e = engine();
    let dtypes: Vec<DType> = match std::env::var("WORLDTOKENS_BENCH_DTYPES") {
        Ok(s) => s.split(',').map(|d| DType::parse(d).unwrap()).collect(),
        Err(_) => vec![DType::BF16, DType::F32],
    };
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    for &(label, m, k, n) in GEMM_SHAPES {
        for &dtype in &dtypes {
            let graph = gemm_graph(&e, m, k, n, dtype);
            graph.run().unwrap();
            g.throughput(Throughput::Elements((2 * m * k * n) as u64));
            let id = BenchmarkId::new(format!("{label} {m}x{k}x{n}"), dtype.name());
            g.bench_function(id, |b| b.iter(|| graph.run().unwrap()));
        }
    }
    g.finish();
}

fn attention(c: &mut Criterion) {
    let e = engine();
    let mut g = c.benchmark_group("attention");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    // (label, Sq, Skv, heads, kv_heads, head_dim, causal, segment length)
    let cases: &[(&str, usize, usize, usize, usize, usize, bool, Option<usize>)] = &[
        ("vision 2x256 segments", 512, 512, 16, 16, 64, false, Some(256)),
        ("text causal GQA", 170, 170, 16, 8, 128, true, None),
        ("adapter cross", 256, 170, 8, 8, 256, false, None),
        ("head cross", 41, 256, 12, 12, 64, false, None),
    ];
    for &(label, sq, skv, h, hkv, d, causal, seg) in cases {
        let q = e.upload("q", &[sq, h * d], &pseudo_random(sq * h * d, 4)).unwrap();
        let k = e.upload("k", &[skv, hkv * d], &pseudo_random(skv * hkv * d, 5)).unwrap();
        let v = e.upload("v", &[skv, hkv * d], &pseudo_random(skv * hkv * d, 6)).unwrap();
        let o = e.zeros("o", &[sq, h * d]).unwrap();
        let ranges = seg.map(|len| {
            let r: Vec<u32> = (0..sq).flat_map(|i| [(i / len * len) as u32, ((i / len + 1) * len) as u32]).collect();
            e.upload_u32("ranges", &r).unwrap()
        });
        let spec = Attention {
            heads: h,
            kv_heads: hkv,
            head_dim: d,
            scale: 1.0 / (d as f32).sqrt(),
            mask: Mask { causal: causal.then_some(0), ranges: ranges.as_ref(), key_mask: None },
        };
        let mut rec = e.recorder();
        kernels::attention(&mut rec, &spec, &q, &k, &v, &o).unwrap();
        let graph = rec.finish().unwrap();
        graph.run().unwrap();
        g.bench_function(label, |b| b.iter(|| graph.run().unwrap()));
    }
    g.finish();
}

fn dispatch_overhead(c: &mut Criterion) {
    let e = engine();
    let mut g = c.benchmark_group("replay");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    let n = 2000;
    let a = e.upload("a", &[64], &[1.0; 64]).unwrap();
    let y = e.zeros("y", &[64]).unwrap();
    let mut rec = e.recorder();
    for _ in 0..n {
        kernels::axpy(&mut rec, 0.5, &a, &y).unwrap();
    }
    let graph = rec.finish().unwrap();
    graph.run().unwrap();
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("2000 tiny dispatches (elem/s = dispatches/s)", |b| b.iter(|| graph.run().unwrap()));
    g.finish();
}

criterion_group!(benches, gemm, attention, dispatch_overhead);
criterion_main!(benches);
