//! Time one GEMM shape under a chosen tuning, to tune kernel shapes for a new adapter:
//!   cargo run --release -p worldtokens-engine --example gemm_probe -- M K N [dtype] [rows] [wg]
//! Prints the median of 5 runs (GPU timestamps where available) and the GFLOPS.

use worldtokens_engine::{probe, DType, DeviceOptions, Engine};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize, d: usize| a.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (m, k, n) = (num(0, 512), num(1, 1024), num(2, 3072));
    let dtype = a.get(3).map(|s| DType::parse(s)).transpose()?.unwrap_or(DType::BF16);
    let mut e = Engine::new(&DeviceOptions::default())?;
    e.tuning.gemm_rows = num(4, e.tuning.gemm_rows as usize) as u32;
    e.tuning.gemm_wg = num(5, e.tuning.gemm_wg as usize) as u32;
    let g = probe::gemm_graph(&e, m, k, n, dtype)?;
    let (ms, source) = probe::median_ms(&g, 5)?;
    let gflops = 2.0 * (m * k * n) as f64 / (ms * 1e6);
    println!(
        "{m}x{k}x{n} {} {:?}: median {ms:.1} ms ({source}), {gflops:.2} GFLOPS on {}",
        dtype.name(),
        e.tuning,
        e.gpu.describe()
    );
    Ok(())
}
