//! `worldtokens bench`: per-chunk latency by the paper's protocol — policy inference only (VLM
//! encoding of the observation and instruction, world-token recomputation, flow integration),
//! batch 1, two 224×224 views, an 8-action chunk, 4 Euler steps (`--batch B`: B observations per
//! step, for throughput). Cold start (device, load and
//! upload, compile, first step) is reported apart from the steady state (median, p10, p90, max over
//! the timed iterations after warm-up), with the VLM / adapter / head split from GPU timestamps.

use crate::builtin;
use crate::flags;
use crate::json::{self, Fields};
use crate::progress::{Progress, Unit};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use worldtokens_engine::{DeviceOptions, Engine, F16Range, GraphStats, TuningReport};
use worldtokens_loader::limits;
use worldtokens_loader::package::read_through;
use worldtokens_loader::{resize_bicubic, Package, Resampler, Rgb8};
use worldtokens_models::layers::Quantization;
use worldtokens_models::policy::{CompileOptions, Observation, Policy, Prefix, Schedule};

#[derive(Args)]
pub struct BenchArgs {
    /// A policy package folder or converted file (default: the built-in `small` random-weight policy)
    #[arg(long, conflicts_with = "preset")]
    model: Option<PathBuf>,
    /// A random-weight preset (full, small, tiny), synthesized into the cache on first use
    #[arg(long)]
    preset: Option<String>,
    /// Camera views per observation (at most 64)
    #[arg(long, default_value_t = 2, value_parser = flags::in_range(1, limits::MAX_CAMERAS))]
    views: usize,
    /// Size of each view fed to the processor, WxH (at most 16384 a side and 4096² pixels)
    #[arg(long, default_value = "224x224", value_parser = flags::image_size)]
    image_size: (usize, usize),
    /// Euler steps of the flow (default: the policy's, 4 for the presets; at most 1000)
    #[arg(long, value_parser = flags::in_range(1, limits::MAX_FLOW_STEPS))]
    steps: Option<usize>,
    /// Timed iterations
    #[arg(long, default_value_t = 10, value_parser = flags::in_range(1, limits::MAX_BENCH_ITERS))]
    iters: usize,
    /// Untimed iterations after the first step
    #[arg(long, default_value_t = 2, value_parser = flags::at_most(limits::MAX_BENCH_ITERS))]
    warmup: usize,
    /// Observations per step, each with its own noise: one compiled graph and one submit for all
    /// (the protocol's is 1; at most 256). Latencies are per step; throughput counts every chunk
    #[arg(long, default_value_t = 1, value_parser = flags::in_range(1, limits::MAX_BATCH))]
    batch: usize,
    /// Recompute the timestep embeddings, modulation vectors and encoder K/V in every flow step
    #[arg(long)]
    no_cache_conditioning: bool,
    /// Time the guided step of real-time chunking: each chunk guided towards the first chunk's
    /// second half (delay 2, the `exp` schedule, β = 5), the action expert's backward pass in
    /// every flow step (batch 1)
    #[arg(long, conflicts_with = "batch")]
    guided: bool,
    /// Storage dtype of the weight matrices (default: the converted file's, else bf16); int8, int4,
    /// int4-g64 or int4-g32 quantize them while loading
    #[arg(long)]
    dtype: Option<String>,
    /// Print one JSON object (fields documented in docs/CLI.md)
    #[arg(long)]
    json: bool,
}

/// The q-quantile of sorted values, interpolated linearly between the order statistics (numpy's
/// default): the median of an even count is the mean of the two middle values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, frac) = (pos.floor() as usize, pos.fract());
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    quantile(v, 0.5)
}

/// Bench a policy; with `detail` (`worldtokens tune`), the kernel choice of every shape too.
pub fn run(opts: &DeviceOptions, a: &BenchArgs, detail: bool) -> Result<(), String> {
    let m = measure(opts, a)?;
    if a.json {
        return print_json(&m, a);
    }
    print_text(&m, a, detail);
    Ok(())
}

#[derive(Serialize)]
struct ColdStart {
    device: f64,
    load: f64,
    compile: f64,
    first_step: f64,
    total: f64,
    read_weights: f64,
}

#[derive(Serialize)]
struct Host {
    prepare: f64,
    encode: f64,
    submit: f64,
}

/// What one bench run measured, for either report.
struct Measured {
    label: String,
    random: bool,
    architecture: String,
    /// `Gpu::describe`'s line, and the adapter's parts for JSON.
    adapter: String,
    adapter_name: String,
    backend: String,
    device_type: String,
    driver: String,
    dtype: &'static str,
    /// The quantized format of the matrices (a quantized file's, or `--dtype int8|int4…`).
    quantization: Option<&'static str>,
    steps: usize,
    horizon: usize,
    action_dim: usize,
    batch: usize,
    /// The guided step of real-time chunking (`--guided`).
    guided: bool,
    cold: ColdStart,
    weight_bytes: u64,
    /// Each timed step's milliseconds, in order and sorted, and their median.
    totals: Vec<f64>,
    sorted: Vec<f64>,
    median: f64,
    /// The GPU split's medians (VLM, adapter, head), where the adapter has timestamps.
    split: Option<[(&'static str, Option<f64>); 3]>,
    host: Host,
    stats: GraphStats,
    choices: TuningReport,
    weights: F16Range,
}

/// Load, compile and time the policy by the protocol.
fn measure(opts: &DeviceOptions, a: &BenchArgs) -> Result<Measured, String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    if a.iters == 0 {
        return Err("--iters must be at least 1".into());
    }
    if a.views == 0 {
        return Err("--views must be at least 1".into());
    }
    let (path, label) = match (&a.model, &a.preset) {
        (Some(m), _) => (m.clone(), m.display().to_string()),
        (None, Some(p)) => (builtin::preset_package(p)?, format!("preset {p}")),
        (None, None) => (builtin::preset_package("small")?, "built-in small preset".to_string()),
    };
    let t = Instant::now();
    let e = Engine::new(opts).map_err(|e| err(&e))?;
    let device_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let mut package = Package::open(&path).map_err(|e| err(&e))?;
    package.notes.iter().for_each(|n| eprintln!("note: {n}"));
    let dtype = Policy::runtime_dtype(&package, a.dtype.as_deref()).map_err(|e| err(&e))?;
    let quantization = match Quantization::of_checkpoint(&package.vlm_weights).map_err(|e| err(&e))? {
        Some(q) => Some(q.format.name()),
        None => dtype.is_quantized().then(|| dtype.name()),
    };
    let random = package.random_weights();
    // The protocol fixes the views: N cameras, each fed at the benchmark's size.
    if package.policy.cameras.len() != a.views {
        eprintln!(
            "timing {} view(s); the package has {} camera(s) ({})",
            a.views,
            package.policy.cameras.len(),
            package.policy.cameras.join(", ")
        );
        package.policy.cameras = (0..a.views).map(|i| format!("view{i}")).collect();
    }
    package.policy.image_size = Some([a.image_size.0, a.image_size.1]);
    let files = package.weight_files();
    let policy = Policy::from_package(&e, package, dtype).map_err(|e| err(&e))?;
    e.finish_uploads().map_err(|e| err(&e))?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    // The yardstick for the load: reading the same weight files once, sequentially (through the
    // page cache, which the load has just warmed: both are measured warm).
    let t = Instant::now();
    let weight_bytes = read_through(&files).map_err(|e| err(&e))?;
    let read_ms = t.elapsed().as_secs_f64() * 1e3;
    let samples = builtin::sample_views();
    let images: Vec<Rgb8> = (0..a.views)
        .map(|i| resize_bicubic(&samples[i % samples.len()], a.image_size.0, a.image_size.1, Resampler::Pil))
        .collect();
    let sizes: Vec<(usize, usize)> = images.iter().map(|i| (i.width, i.height)).collect();
    let head = &policy.config().action_head;
    let state = vec![0.0f32; head.state_dim];
    let with_state = head.state_dim > 0;
    let copts = CompileOptions {
        max_instruction_tokens: 32,
        with_state,
        steps: a.steps,
        cache_conditioning: !a.no_cache_conditioning,
        batch: a.batch,
        guidance: a.guided,
        ..CompileOptions::new(&sizes)
    };
    let steps = a.steps.unwrap_or(head.num_inference_steps);
    let (horizon, action_dim) = (head.action_horizon, head.action_dim);
    let t = Instant::now();
    let mut compiled = policy.compile(&e, &copts).map_err(|e| err(&e))?;
    let compile_ms = t.elapsed().as_secs_f64() * 1e3;
    let obs = Observation {
        images: &images,
        instruction: builtin::INSTRUCTION,
        state: if with_state { Some(&state) } else { None },
        noise: None,
        prefix: None,
    };
    // The same observation in every row; each row draws its own noise.
    let mut batch = vec![obs; a.batch];
    let first = compiled.act_batch(&e, &batch).map(|mut chunks| chunks.swap_remove(0)).map_err(|e| err(&e))?;
    // Guided: every later step continues the first chunk's second half (what a robot that
    // executed half of it would pass).
    let half = horizon / 2;
    let prev = first.actions[half * action_dim..].to_vec();
    if a.guided {
        batch[0].prefix = Some(Prefix {
            actions: &prev,
            delay: 2.min(horizon - half),
            horizon: horizon - half,
            schedule: Schedule::Exp,
            max_guidance: 5.0,
            statistics: None,
        });
    }
    let mut step = || compiled.act_batch(&e, &batch).map(|mut chunks| chunks.swap_remove(0)).map_err(|e| err(&e));
    let first_ms = first.total_ms;
    let mut bar = Progress::new("bench", a.warmup + a.iters, Unit::Steps);
    for i in 0..a.warmup {
        step()?;
        bar.set(i + 1);
    }
    let mut totals = Vec::new();
    let mut regions: Vec<(String, Vec<f64>)> = Vec::new();
    let mut host: [Vec<f64>; 3] = Default::default();
    for i in 0..a.iters {
        let chunk = step()?;
        totals.push(chunk.total_ms);
        for (v, ms) in host.iter_mut().zip([chunk.host_ms.prepare, chunk.host_ms.encode, chunk.host_ms.submit]) {
            v.push(ms);
        }
        for (name, ms) in chunk.gpu_ms {
            match regions.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => v.push(ms),
                None => regions.push((name, vec![ms])),
            }
        }
        bar.set(a.warmup + i + 1);
    }
    let mut sorted = totals.clone();
    sorted.sort_by(f64::total_cmp);
    let med = quantile(&sorted, 0.5);
    let region = |names: &[&str]| -> Option<f64> {
        let mut sum = 0.0;
        for n in names {
            sum += median(&mut regions.iter().find(|(r, _)| r == n)?.1.clone());
        }
        Some(sum)
    };
    let split = [("vlm", region(&["vision", "text"])), ("adapter", region(&["adapter"])), ("head", region(&["head"]))];
    let [prepare, encode, submit] = host.map(|mut v| median(&mut v));
    let info = &e.gpu.info;
    Ok(Measured {
        label,
        random,
        architecture: format!("{:?}", policy.config().architecture),
        adapter: e.gpu.describe(),
        adapter_name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
        dtype: dtype.name(),
        quantization,
        steps,
        horizon,
        action_dim,
        batch: a.batch,
        guided: a.guided,
        cold: ColdStart {
            device: device_ms,
            load: load_ms,
            compile: compile_ms,
            first_step: first_ms,
            total: device_ms + load_ms + compile_ms + first_ms,
            read_weights: read_ms,
        },
        weight_bytes,
        totals,
        sorted,
        median: med,
        split: (!regions.is_empty()).then_some(split),
        host: Host { prepare, encode, submit },
        stats: compiled.stats(),
        choices: e.tuning_report(),
        weights: e.weights_f16_range(),
    })
}

/// The JSON report (fields documented in docs/CLI.md).
fn print_json(m: &Measured, a: &BenchArgs) -> Result<(), String> {
    #[derive(Serialize)]
    struct Steps<'a> {
        median: f64,
        p10: f64,
        p90: f64,
        max: f64,
        samples: &'a [f64],
    }
    #[derive(Serialize)]
    struct GraphShape {
        dispatches: usize,
        compute_passes: usize,
        submits: usize,
        weight_bytes: u64,
    }
    /// The GPU split's medians, or why there is none.
    #[derive(Serialize)]
    #[serde(untagged)]
    enum Split {
        Unavailable(&'static str),
        Medians(Fields<&'static str, f64>),
    }
    #[derive(Serialize)]
    struct Out<'a> {
        model: &'a str,
        random_weights: bool,
        architecture: String,
        adapter: &'a str,
        backend: String,
        device_type: String,
        driver: String,
        dtype: &'a str,
        quantization: Option<&'a str>,
        views: usize,
        image_size: [usize; 2],
        steps: usize,
        action_horizon: usize,
        action_dim: usize,
        batch: usize,
        guided: bool,
        cache_conditioning: bool,
        warmup: usize,
        iters: usize,
        cold_start_ms: &'a ColdStart,
        weight_file_bytes: u64,
        step_ms: Steps<'a>,
        gpu_split_ms: Split,
        host_ms: &'a Host,
        per_step: GraphShape,
        actions_per_second: f64,
        chunks_per_second: f64,
        kernel_choices: crate::kernel_report::ChoicesJson,
    }
    let gpu_split_ms = match &m.split {
        None => Split::Unavailable("unavailable (the adapter has no timestamp queries)"),
        Some(split) => Split::Medians(Fields(split.iter().filter_map(|(n, v)| v.map(|v| (*n, v))).collect())),
    };
    let (sorted, med, horizon, stats) = (&m.sorted, m.median, m.horizon, &m.stats);
    json::print(&Out {
        model: &m.label,
        random_weights: m.random,
        architecture: m.architecture.clone(),
        adapter: &m.adapter_name,
        backend: m.backend.clone(),
        device_type: m.device_type.clone(),
        driver: m.driver.clone(),
        dtype: m.dtype,
        quantization: m.quantization,
        views: a.views,
        image_size: [a.image_size.0, a.image_size.1],
        steps: m.steps,
        action_horizon: horizon,
        action_dim: m.action_dim,
        batch: m.batch,
        guided: m.guided,
        cache_conditioning: !a.no_cache_conditioning,
        warmup: a.warmup,
        iters: a.iters,
        cold_start_ms: &m.cold,
        weight_file_bytes: m.weight_bytes,
        step_ms: Steps {
            median: med,
            p10: quantile(sorted, 0.1),
            p90: quantile(sorted, 0.9),
            max: *sorted.last().expect("iters ≥ 1"),
            samples: &m.totals,
        },
        gpu_split_ms,
        host_ms: &m.host,
        per_step: GraphShape {
            dispatches: stats.dispatches,
            compute_passes: stats.compute_passes,
            submits: stats.submits,
            weight_bytes: stats.weight_bytes,
        },
        actions_per_second: (m.batch * horizon) as f64 / (med / 1e3),
        chunks_per_second: m.batch as f64 * 1e3 / med,
        kernel_choices: crate::kernel_report::json(&m.choices, &m.weights),
    })
}

/// The text report.
fn print_text(m: &Measured, a: &BenchArgs, detail: bool) {
    let (sorted, med, c, stats) = (&m.sorted, m.median, &m.cold, &m.stats);
    let (horizon, action_dim, steps) = (m.horizon, m.action_dim, m.steps);
    println!("worldtokens bench — {}{}", m.label, if m.random { " (RANDOM weights)" } else { "" });
    println!("adapter      {}", m.adapter);
    println!("kernels      {}", crate::kernel_report::summary(&m.choices));
    if detail {
        crate::kernel_report::table(&m.choices).iter().for_each(|l| println!("{l}"));
        if let Some(w) = crate::kernel_report::weights_line(&m.weights) {
            println!("weights      {w}");
        }
    }
    println!(
        "protocol     {} view(s) {}×{}, batch {}, {horizon} actions × {action_dim}, {steps} Euler steps{}, weights {}, conditioning {}",
        a.views,
        a.image_size.0,
        a.image_size.1,
        m.batch,
        if m.guided { " guided (real-time chunking)" } else { "" },
        match m.quantization {
            Some(q) if q != m.dtype => format!("{q} (the rest {})", m.dtype),
            _ => m.dtype.to_string(),
        },
        if a.no_cache_conditioning { "recomputed every step" } else { "cached" }
    );
    println!(
        "cold start   device {:.0} ms, load + upload {:.0} ms, compile {:.0} ms, first step {:.0} ms",
        c.device, c.load, c.compile, c.first_step
    );
    println!(
        "load         {:.2}× the time to read the {:.1} MB of weight files ({:.0} ms, page cache warm for both)",
        c.load / c.read_weights.max(1e-3),
        m.weight_bytes as f64 / 1e6,
        c.read_weights
    );
    println!(
        "steady state median {med:.1} ms  p10 {:.1}  p90 {:.1}  max {:.1}  ({} iterations after {} warm-up)",
        quantile(sorted, 0.1),
        quantile(sorted, 0.9),
        sorted.last().expect("iters ≥ 1"),
        a.iters,
        a.warmup
    );
    match &m.split {
        None => println!("split        unavailable (the adapter has no timestamp queries)"),
        Some(split) => {
            let parts: Vec<String> = split.iter().filter_map(|(n, v)| v.map(|v| format!("{n} {v:.1} ms"))).collect();
            println!("split (GPU)  {}", parts.join(", "));
        }
    }
    let h = &m.host;
    println!(
        "host (CPU)   prepare inputs {:.2} ms, encode {:.2} ms, submit {:.2} ms (medians)",
        h.prepare, h.encode, h.submit
    );
    println!(
        "per step     {} dispatches, {} compute pass(es), {} submit; {:.1} MB of weights read",
        stats.dispatches,
        stats.compute_passes,
        stats.submits,
        stats.weight_bytes as f64 / 1e6
    );
    let chunks = m.batch as f64 * 1e3 / med;
    println!("throughput   {:.1} actions/s ({chunks:.2} chunks/s)", chunks * horizon as f64);
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        assert_eq!(quantile(&[221.0, 227.0], 0.5), 224.0, "the median of two is their mean");
        assert_eq!(quantile(&[1.0, 2.0, 3.0], 0.5), 2.0);
        assert_eq!(quantile(&[85.0, 88.0, 98.0], 0.9), 96.0);
        assert_eq!(quantile(&[5.0], 0.1), 5.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
