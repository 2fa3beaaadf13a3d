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
    let x = e.upload("x", &[m, k], &vec![0.01; m * k])?;
    let w = e.upload_weight("w", &[n, k], dtype, &vec![0.02; n * k])?;
    let y = e.zeros("y", &[m, n])?;
    let mut rec = e.recorder();
    kernels::linear(&mut rec, &x, &w, None, &y, Epilogue::NONE)?;
    let g = rec.finish()?;
    g.run()?;
    let mut t: Vec<f64> = (0..5).map(|_| g.run().map(|r| r.wall_ms)).collect::<Result<_, _>>()?;
    t.sort_by(f64::total_cmp);
    let gflops = 2.0 * (m * k * n) as f64 / (t[2] * 1e6);
    println!(
        "{m}x{k}x{n} {} {:?}: median {:.1} ms, {gflops:.2} GFLOPS on {}",
        dtype.name(),
        e.tuning,
        t[2],
        e.gpu.describe()
    );
    Ok(())
}
