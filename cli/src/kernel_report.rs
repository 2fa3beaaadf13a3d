//! How the CLI shows the engine's kernel choices (`bench`'s `kernels` lines and its JSON
//! `kernel_choices`, `tune`'s table): one summary line, one line per shape, and the JSON form.

use serde::Serialize;
use worldtokens_engine::choices::{Choice, Timing};
use worldtokens_engine::{Autotune, F16Range, TuningReport};

/// One line on the weights against f16's range, where the device has f16 paths to offer.
pub fn weights_line(w: &F16Range) -> Option<String> {
    (w.values > 0).then(|| {
        format!(
            "{} of {} f32/bf16 weight values beyond f16's range (their GEMMs stay off the f16 paths), {:.3}% below \
             f16's normal range (kept with ≤ 2⁻²⁵ error)",
            w.beyond,
            w.values,
            100.0 * w.subnormal as f64 / w.values as f64
        )
    })
}

/// One line on where the kernel choices came from.
pub fn summary(r: &TuningReport) -> String {
    let (cached, measured) = ((r.gemms.len() + r.attention.len()).saturating_sub(r.measured), r.measured);
    let mut s = if r.gemms.is_empty() && r.attention.is_empty() {
        match r.mode {
            Autotune::Off => "fixed table (tuning off)".to_string(),
            _ => "fixed table (no cached choices; this adapter measures only when asked, or has no timestamps)"
                .to_string(),
        }
    } else {
        format!(
            "tuned: {} GEMM and {} attention shapes, {measured} measured now, {cached} from the cache",
            r.gemms.len(),
            r.attention.len()
        )
    };
    if let Some(f) = &r.file {
        s.push_str(&format!(" ({})", f.display()));
    }
    if let Some(n) = &r.note {
        s.push_str(&format!("; note: {n}"));
    }
    if let Some(e) = &r.save_error {
        s.push_str(&format!("; not saved: {e}"));
    }
    s
}

fn timings(t: &[Timing]) -> String {
    t.iter()
        .map(|t| match &t.result {
            Ok(us) => format!("{} {us:.1}", t.kernel),
            Err(e) => format!("{} – ({e})", t.kernel),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The table `tune` prints: per shape, the choice and every candidate's µs per dispatch.
pub fn table(r: &TuningReport) -> Vec<String> {
    let mut lines = Vec::new();
    for (s, c) in &r.gemms {
        lines.push(format!(
            "  gemm {:>5}×{:<5}×{:<5} {} {}{}{} -> {:<8} {}{}",
            s.m,
            s.n,
            s.k,
            s.wdt.name(),
            if s.glu { "glu " } else { "" },
            if s.batches > 1 { format!("×{} ", s.batches) } else { String::new() },
            if s.half_ok { "" } else { "f32-only " },
            c.kernel.name(),
            timings(&c.timings),
            if c.cached { " (cached)" } else { "" }
        ));
    }
    for (s, c) in &r.attention {
        lines.push(format!(
            "  attention {}q×{}kv heads {}/{} d {}{} -> {:<6} {}{}",
            s.sq,
            s.skv,
            s.heads,
            s.kv_heads,
            s.head_dim,
            if s.causal { " causal" } else { "" },
            c.kernel.name(),
            timings(&c.timings),
            if c.cached { " (cached)" } else { "" }
        ));
    }
    lines
}

/// `kernel_choices` in bench's JSON.
#[derive(Serialize)]
pub struct ChoicesJson {
    mode: String,
    file: Option<String>,
    note: Option<String>,
    measured: usize,
    shapes: Vec<ShapeJson>,
    weights_f16: WeightsJson,
}

/// The f32/bf16 weight values against f16's range (all zero where the device has no f16 path).
#[derive(Serialize)]
struct WeightsJson {
    values: u64,
    beyond: u64,
    subnormal: u64,
}

#[derive(Serialize)]
struct ShapeJson {
    op: &'static str,
    shape: String,
    kernel: String,
    cached: bool,
    /// µs per dispatch of each eligible candidate (`null`: not eligible here).
    candidates_us: crate::json::Fields<String, Option<f64>>,
}

fn shape_json<K>(op: &'static str, shape: String, c: &Choice<K>, kernel: String) -> ShapeJson {
    ShapeJson {
        op,
        shape,
        kernel,
        cached: c.cached,
        candidates_us: crate::json::Fields(
            c.timings.iter().map(|t| (t.kernel.clone(), t.result.as_ref().ok().copied())).collect(),
        ),
    }
}

pub fn json(r: &TuningReport, w: &F16Range) -> ChoicesJson {
    let mut shapes = Vec::new();
    for (s, c) in &r.gemms {
        shapes.push(shape_json("gemm", s.to_string(), c, c.kernel.name()));
    }
    for (s, c) in &r.attention {
        shapes.push(shape_json("attention", s.to_string(), c, c.kernel.name()));
    }
    ChoicesJson {
        mode: format!("{:?}", r.mode).to_lowercase(),
        file: r.file.as_ref().map(|f| f.display().to_string()),
        note: r.note.clone(),
        measured: r.measured,
        shapes,
        weights_f16: WeightsJson { values: w.values, beyond: w.beyond, subnormal: w.subnormal },
    }
}
