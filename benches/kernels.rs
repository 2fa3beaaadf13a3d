//! Kernel benchmarks at the policy's real shapes: GEMM GFLOPS (criterion reports FLOP/s as
//! "elem/s"), attention time, and the per-dispatch overhead of a replayed graph.
//!
//! Runs on the adapter the engine picks (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME`, or
//! `WORLDTOKENS_BENCH_SOFTWARE=1` for the software adapter). Results: docs/BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::time::Duration;
use worldtokens::engine::{probe, DType, DeviceOptions, Engine};
use worldtokens::models::tools::shapes::{POLICY_ATTENTION, POLICY_GEMM_SHAPES};

fn engine() -> Engine {
    let software = std::env::var("WORLDTOKENS_BENCH_SOFTWARE").is_ok_and(|v| v != "0");
    let e = Engine::new(&DeviceOptions { software, ..Default::default() }).unwrap_or_else(|e| panic!("{e}"));
    eprintln!("adapter: {}  tuning: {:?}", e.gpu.describe(), e.tuning);
    e
}

fn gemm(c: &mut Criterion) {
    let e = engine();
    let dtypes: Vec<DType> = match std::env::var("WORLDTOKENS_BENCH_DTYPES") {
        Ok(s) => s.split(',').map(|d| DType::parse(d).unwrap()).collect(),
        Err(_) => vec![DType::BF16, DType::F32],
    };
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    for &(label, m, k, n) in POLICY_GEMM_SHAPES {
        for &dtype in &dtypes {
            let graph = probe::gemm_graph(&e, m, k, n, dtype).unwrap();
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
    for case in POLICY_ATTENTION {
        let graph = probe::attention_graph(&e, case).unwrap();
        graph.run().unwrap();
        g.bench_function(case.0, |b| b.iter(|| graph.run().unwrap()));
    }
    g.finish();
}

fn dispatch_overhead(c: &mut Criterion) {
    let e = engine();
    let mut g = c.benchmark_group("replay");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    let n = 2000;
    let graph = probe::dispatch_graph(&e, n).unwrap();
    graph.run().unwrap();
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("2000 tiny dispatches (elem/s = dispatches/s)", |b| b.iter(|| graph.run().unwrap()));
    g.finish();
}

criterion_group!(benches, gemm, attention, dispatch_overhead);
criterion_main!(benches);
