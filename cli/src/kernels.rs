//! `worldtokens kernels`: kernel throughput at the policy's shapes on the selected adapter.

use crate::json;
use clap::Args;
use serde::Serialize;
use worldtokens_engine::{probe, DType, DeviceOptions, Engine};
use worldtokens_models::tools::shapes::{POLICY_ATTENTION, POLICY_GEMM_SHAPES};

#[derive(Args)]
pub struct KernelsArgs {
    /// Weight dtype(s) for the GEMMs, comma-separated: bf16, f16, f32, int8, int4 (groups of 128) or
    /// int4-g32 / -g64 (quantized on the host; an int4 shape whose K is not a whole number of groups is skipped)
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Timed runs per measurement (the median is reported)
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// Print one JSON object instead of text
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct Gemm {
    label: &'static str,
    m: usize,
    k: usize,
    n: usize,
    dtype: &'static str,
    median_ms: f64,
    gflops: f64,
    /// Weight bytes read per ms, for the shapes with few rows (M ≤ 64), which are bound by them.
    #[serde(skip_serializing_if = "Option::is_none")]
    weight_gbps: Option<f64>,
    timing: &'static str,
}

#[derive(Serialize)]
struct Attention {
    label: &'static str,
    sq: usize,
    skv: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    causal: bool,
    segment: Option<usize>,
    /// QKᵀ and PV over the keys each query actually attends to.
    flops: f64,
    median_ms: f64,
    gflops: f64,
    timing: &'static str,
}

/// Rows at or below which a GEMM reads each weight about once and is bound by those reads.
const FEW_ROWS: usize = 64;

/// FLOPs of an attention case: 2 · 2 · head_dim per (query, head, attended key).
fn attention_flops(case: &probe::AttentionCase) -> f64 {
    let &(_, sq, skv, heads, _, d, causal, seg) = case;
    let pairs = match (causal, seg) {
        (true, _) => (1..=sq).map(|i| i.min(skv)).sum::<usize>(),
        (false, Some(len)) => sq * len,
        (false, None) => sq * skv,
    };
    4.0 * (d * heads * pairs) as f64
}

/// The `--json` object.
#[derive(Serialize)]
struct Out {
    adapter: String,
    gemm: Vec<Gemm>,
    attention: Vec<Attention>,
    dispatch_overhead_us: f64,
    dispatch_gpu_us: f64,
    dispatch_encode_us: f64,
}

pub fn run(opts: &DeviceOptions, args: &KernelsArgs) -> Result<(), String> {
    let dtypes: Vec<DType> =
        args.dtype.split(',').map(DType::parse).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
    let e = Engine::new(opts).map_err(|e| e.to_string())?;
    let say = |s: String| if !args.json { println!("{s}") } else { eprintln!("{s}") };
    say(format!("adapter: {}", e.gpu.describe()));
    say(format!(
        "tuning: {:?}; timing: {}",
        e.tuning,
        if e.caps.timestamps { "GPU timestamps" } else { "CPU wall-clock" }
    ));
    let mut gemms = Vec::new();
    for &(label, m, k, n) in POLICY_GEMM_SHAPES {
        for &dtype in &dtypes {
            if matches!(dtype, DType::Int4 { group } if k % group as usize != 0) {
                continue; // such a matrix stays 16-bit in a quantized policy
            }
            let g = probe::gemm_graph(&e, m, k, n, dtype).map_err(|e| e.to_string())?;
            let (ms, source) = probe::median_ms(&g, args.iters).map_err(|e| e.to_string())?;
            let gflops = 2.0 * (m * k * n) as f64 / (ms * 1e6);
            // W as stored, rows padded to 8 columns, and a quantized W's f32 scales.
            let scales = match dtype {
                DType::Int8 => n,
                DType::Int4 { group } => n * k / group as usize,
                _ => 0,
            };
            let weight_bytes = (dtype.bytes_for(n * k.div_ceil(8) * 8) + 4 * scales) as f64;
            let weight_gbps = (m <= FEW_ROWS).then(|| weight_bytes / (ms * 1e6));
            let bw = weight_gbps.map(|g| format!("  {g:>7.2} GB/s of weights")).unwrap_or_default();
            say(format!(
                "gemm {label:<28} {m:>4}x{k:<5}x{n:<5} {:<4} {ms:>9.2} ms  {gflops:>7.2} GFLOPS{bw} ({source})",
                dtype.name()
            ));
            gemms.push(Gemm {
                label,
                m,
                k,
                n,
                dtype: dtype.name(),
                median_ms: ms,
                gflops,
                weight_gbps,
                timing: source,
            });
        }
    }
    let mut attn = Vec::new();
    for case in POLICY_ATTENTION {
        let g = probe::attention_graph(&e, case).map_err(|e| e.to_string())?;
        let (ms, source) = probe::median_ms(&g, args.iters).map_err(|e| e.to_string())?;
        let flops = attention_flops(case);
        let gflops = flops / (ms * 1e6);
        say(format!("attention {:<24} {ms:>9.2} ms  {gflops:>7.2} GFLOPS ({source})", case.0));
        let &(label, sq, skv, heads, kv_heads, head_dim, causal, segment) = case;
        attn.push(Attention {
            label,
            sq,
            skv,
            heads,
            kv_heads,
            head_dim,
            causal,
            segment,
            flops,
            median_ms: ms,
            gflops,
            timing: source,
        });
    }
    let n = 2000;
    let g = probe::dispatch_graph(&e, n).map_err(|e| e.to_string())?;
    let (wall, _) = probe::median_wall_ms(&g, args.iters).map_err(|e| e.to_string())?;
    let (gpu, source) = probe::median_ms(&g, args.iters).map_err(|e| e.to_string())?;
    let encode = g.run().map_err(|e| e.to_string())?.encode_ms;
    let (per_wall, per_gpu, per_encode) = (wall * 1e3 / n as f64, gpu * 1e3 / n as f64, encode * 1e3 / n as f64);
    say(format!(
        "replayed graph: {per_wall:.1} µs per dispatch wall-clock, {per_gpu:.1} µs on the GPU ({source}), \
         {per_encode:.2} µs encoding; {n} tiny dispatches, one submit"
    ));
    if args.json {
        json::print(&Out {
            adapter: e.gpu.describe(),
            gemm: gemms,
            attention: attn,
            dispatch_overhead_us: per_wall,
            dispatch_gpu_us: per_gpu,
            dispatch_encode_us: per_encode,
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::attention_flops;

    #[test]
    fn attention_flops_count_the_attended_keys() {
        // 4 · head_dim · heads per (query, key) pair.
        assert_eq!(attention_flops(&("full", 3, 5, 2, 2, 8, false, None)), 4.0 * 8.0 * 2.0 * 15.0);
        // Causal: row i sees i + 1 keys: 1 + 2 + 3.
        assert_eq!(attention_flops(&("causal", 3, 3, 1, 1, 4, true, None)), 4.0 * 4.0 * 6.0);
        // Two segments of 2: each row sees its own 2 keys.
        assert_eq!(attention_flops(&("segments", 4, 4, 1, 1, 4, false, Some(2))), 4.0 * 4.0 * 8.0);
    }
}
