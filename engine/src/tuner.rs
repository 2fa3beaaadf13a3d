//! Kernel choices measured on the adapter at hand (docs/DESIGN.md, "Tuning per adapter"): the
//! generic measure-check-cache machinery. Each operation's measurement (its candidates and random
//! inputs) lives beside its launcher (`kernels::gemm`, `kernels::attention`) and hands this module
//! a way to record each candidate.
//!
//! A launcher with more than one kernel for an operation (the register, tiled SIMT, f16 SIMT and
//! cooperative-matrix GEMMs; the row-per-invocation and flash attention kernels) asks [`choose`]
//! which one to record for its shape. The answer comes from, in order: a choice measured in this
//! process; the on-disk cache of this adapter, driver and engine build (`crate::choices`); a
//! fresh measurement ([`pick`]), when the adapter has GPU timestamps and the mode allows it
//! (hardware adapters by default); or the fixed table (`Tuning`). A measurement times every
//! candidate that records and compiles on this device on random inputs of the shape, checks each
//! one's result against the reference kernel (register GEMM, row attention) and keeps the fastest
//! that agrees. The fixed table's choice wins any near tie, so a tuned software adapter keeps
//! today's kernels unless another is clearly faster.

use crate::choices::{Choice, Shape, Timing, TuningReport};
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::graph::{Graph, Recorder};
use crate::tensor::Tensor;

/// Runs of each candidate's graph; the median is kept.
const RUNS: usize = 5;
/// Dispatches per run, so one run is long enough for timestamps to resolve.
pub(crate) const REPS: usize = 4;
/// A fixed-table choice within this factor of the fastest is kept (near ties do not flip).
const TIE: f64 = 1.05;

impl Engine {
    /// What this engine chose for every shape its launchers asked about (measured, or read from
    /// the cache), and where the choices are cached.
    pub fn tuning_report(&self) -> TuningReport {
        self.choices.lock().unwrap_or_else(|p| p.into_inner()).report()
    }
}

/// The kernel for `shape`: this process's or the cache's choice where `usable` accepts it
/// (unless forced to measure again), else a measurement where one may be made, else `fixed`.
/// A launcher whose user named its kernel (`Tuning::gemm_forced`) does not ask.
pub(crate) fn choose<S: Shape>(
    engine: &Engine,
    shape: S,
    fixed: S::Kernel,
    usable: impl Fn(S::Kernel) -> bool,
    measure: impl FnOnce() -> Result<Choice<S::Kernel>>,
) -> Result<S::Kernel> {
    let lock = || engine.choices.lock().map_err(|_| Error::Gpu("tuning state poisoned".into()));
    match lock()?.lookup(shape, usable) {
        Ok(kernel) => return Ok(kernel),
        Err(false) => return Ok(fixed),
        Err(true) => {}
    }
    // Measured without the lock: a measurement records and runs graphs of its own.
    let choice = measure()?;
    let kernel = choice.kernel;
    lock()?.insert(shape, choice);
    Ok(kernel)
}

/// Largest deviation from `reference`, relative to its largest magnitude (NaN anywhere: infinite).
fn deviation(reference: &[f32], other: &[f32]) -> f64 {
    let scale = reference.iter().fold(0f64, |m, v| m.max(v.abs() as f64)).max(1e-30);
    let mut worst = 0f64;
    for (a, b) in reference.iter().zip(other) {
        let d = (*a as f64 - *b as f64).abs();
        if !d.is_finite() {
            return f64::INFINITY;
        }
        worst = worst.max(d);
    }
    if reference.len() != other.len() {
        return f64::INFINITY;
    }
    worst / scale
}

/// Median GPU milliseconds of `graph` per dispatch repetition, and its output.
fn time_graph(graph: &Graph) -> Result<(f64, Vec<f32>)> {
    let mut times = Vec::with_capacity(RUNS);
    let mut out = Vec::new();
    graph.run()?; // warm-up: first-use costs stay out of the timing
    for _ in 0..RUNS {
        let r = graph.run()?;
        let ms: f64 = r.gpu_ms.iter().map(|(_, ms)| ms).sum();
        times.push(ms / REPS as f64);
        out = r.outputs.into_iter().next().unwrap_or_default();
    }
    times.sort_by(f64::total_cmp);
    Ok((times[RUNS / 2], out))
}

/// Time every candidate `record` admits, check each against the first (the reference), and keep
/// the fastest that agrees within its tolerance; `fixed` wins a near tie.
pub(crate) fn pick<K: Copy + PartialEq>(
    engine: &Engine,
    candidates: &[(K, String, f64)],
    fixed: K,
    record: &dyn Fn(&mut Recorder, K, &Tensor) -> Result<()>,
    out_shape: &[usize],
) -> Result<Choice<K>> {
    let mut timings = Vec::new();
    let mut reference: Option<Vec<f32>> = None;
    let mut best: Option<(K, f64)> = None;
    let mut fixed_us = None;
    for (i, (kernel, name, tol)) in candidates.iter().enumerate() {
        let y = engine.zeros(&format!("tuning output {name}"), out_shape)?;
        let built = (|| {
            let mut rec = engine.recorder();
            for _ in 0..REPS {
                record(&mut rec, *kernel, &y)?;
            }
            rec.output(&y)?;
            rec.finish()
        })();
        let result = built.and_then(|g| time_graph(&g));
        // A device lost while measuring is not a candidate's failure.
        engine.check_device()?;
        let result = match result {
            Err(e) => Err(e.to_string()),
            Ok((ms, out)) => match &reference {
                None if i == 0 => {
                    reference = Some(out);
                    Ok(ms * 1e3)
                }
                None => Err("the reference kernel did not run".into()),
                Some(r) => {
                    let dev = deviation(r, &out);
                    if dev <= *tol {
                        Ok(ms * 1e3)
                    } else {
                        Err(format!("deviates {dev:.2e} from the reference (tolerance {tol:.0e})"))
                    }
                }
            },
        };
        if let Ok(us) = result {
            if best.is_none_or(|(_, b)| us < b) {
                best = Some((*kernel, us));
            }
            if *kernel == fixed {
                fixed_us = Some(us);
            }
        }
        timings.push(Timing { kernel: name.clone(), result });
    }
    let kernel = match (best, fixed_us) {
        (Some((_, b)), Some(f)) if f <= b * TIE => fixed,
        (Some((k, _)), _) => k,
        (None, _) => fixed,
    };
    Ok(Choice { kernel, timings, cached: false })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deviation_is_relative_and_catches_nan() {
        assert_eq!(deviation(&[2.0, -4.0], &[2.0, -4.0]), 0.0);
        assert!((deviation(&[2.0, -4.0], &[2.0, -3.96]) - 0.01).abs() < 1e-6);
        assert_eq!(deviation(&[1.0], &[f32::NAN]), f64::INFINITY);
        assert_eq!(deviation(&[1.0, 2.0], &[1.0]), f64::INFINITY);
    }
}
