//! Ready-made graphs of one kernel at a given shape, for measuring an adapter: shared by the
//! criterion benches, `worldtokens kernels` and the `gemm_probe` example so they all time the same
//! thing. The policy's shapes themselves are the models crate's (`models::tools::shapes`).

use crate::engine::Engine;
use crate::error::Result;
use crate::graph::Graph;
use crate::kernels::{self, Activation, Attention, Epilogue, Mask};
use crate::rng::SplitMix64;
use crate::tensor::DType;

/// Deterministic values in [-0.05, 0.05), so runs are repeatable.
fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
    SplitMix64::new(seed).vec(n, 0.05)
}

/// One `y = gelu_tanh(x·Wᵀ + b)` of M × K × N with W stored in `dtype`.
pub fn gemm_graph(e: &Engine, m: usize, k: usize, n: usize, dtype: DType) -> Result<Graph> {
    let x = e.upload("x", &[m, k], &pseudo_random(m * k, 1))?;
    let w = e.upload_weight("w", &[n, k], dtype, &pseudo_random(n * k, 2))?;
    let b = e.upload("b", &[n], &pseudo_random(n, 3))?;
    let y = e.zeros("y", &[m, n])?;
    let mut rec = e.recorder();
    let gelu = Epilogue::act(Activation::GeluTanh);
    kernels::Linear { bias: Some(&b), epilogue: gelu, ..kernels::Linear::new(&x, &w, &y) }.record(&mut rec)?;
    rec.finish()
}

/// An attention case: (label, Sq, Skv, heads, kv_heads, head_dim, causal, segment length).
pub type AttentionCase = (&'static str, usize, usize, usize, usize, usize, bool, Option<usize>);

pub fn attention_graph(e: &Engine, case: &AttentionCase) -> Result<Graph> {
    let &(_, sq, skv, h, hkv, d, causal, seg) = case;
    let q = e.upload("q", &[sq, h * d], &pseudo_random(sq * h * d, 4))?;
    let k = e.upload("k", &[skv, hkv * d], &pseudo_random(skv * hkv * d, 5))?;
    let v = e.upload("v", &[skv, hkv * d], &pseudo_random(skv * hkv * d, 6))?;
    let o = e.zeros("o", &[sq, h * d])?;
    let ranges = seg.map(|len| Mask::segments(&vec![len; sq / len]));
    let spec = Attention {
        kernel: None,
        heads: h,
        kv_heads: hkv,
        head_dim: d,
        scale: 1.0 / (d as f32).sqrt(),
        mask: Mask { causal: causal.then_some(0), ranges: ranges.as_deref(), key_mask: None },
        prep: None,
    };
    let mut rec = e.recorder();
    kernels::attention(&mut rec, &spec, &q, &k, &v, &o)?;
    rec.finish()
}

/// `n` tiny dispatches in one graph: replay cost per dispatch.
pub fn dispatch_graph(e: &Engine, n: usize) -> Result<Graph> {
    let a = e.upload("a", &[64], &[1.0; 64])?;
    let y = e.zeros("y", &[64])?;
    let mut rec = e.recorder();
    for _ in 0..n {
        kernels::axpy(&mut rec, 0.5, &a, &y)?;
    }
    rec.finish()
}

/// Median CPU wall-clock of `iters` runs after one warm-up (encode, submit, wait, read back).
pub fn median_wall_ms(g: &Graph, iters: usize) -> Result<(f64, &'static str)> {
    g.run()?;
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        t.push(g.run()?.wall_ms);
    }
    t.sort_by(f64::total_cmp);
    Ok((t[t.len() / 2], "wall"))
}

/// Median of `iters` runs after one warm-up: GPU time of the whole graph where the adapter has
/// timestamps, CPU wall-clock (submit to readback) otherwise. Returns (ms, "gpu" | "wall").
pub fn median_ms(g: &Graph, iters: usize) -> Result<(f64, &'static str)> {
    g.run()?;
    let mut t = Vec::with_capacity(iters);
    let mut source = "wall";
    for _ in 0..iters.max(1) {
        let r = g.run()?;
        if r.gpu_ms.is_empty() {
            t.push(r.wall_ms);
        } else {
            source = "gpu";
            t.push(r.gpu_ms.iter().map(|(_, ms)| ms).sum());
        }
    }
    t.sort_by(f64::total_cmp);
    Ok((t[t.len() / 2], source))
}
