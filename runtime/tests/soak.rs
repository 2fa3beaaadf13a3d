//! Soak: many control steps of the `tiny` preset on one compiled step. Every 20th step uses the
//! same explicit noise and must give bit-identical actions; the engine's object counters
//! (`Engine::counters()`: buffers, bind groups, pipelines, shader modules) must not move after the
//! first step; the resident memory must stay flat; and nothing in the cache folder may change.
//! CI runs 60 steps (a leak over 0.3 MiB a step fails its 16 MiB bound; the one it found was
//! 1.8 MiB a step); `benches/soak.sh` runs 10,000 (`SOAK_STEPS`) in release and prints the
//! numbers recorded in docs/RELIABILITY.md.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;
use worldtokens_engine::DType;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};
use worldtokens_models::tools::presets::sample_views;
use worldtokens_runtime::cache;
use worldtokens_test_support::engines::{engine, Setup};

/// Resident set size in bytes (Linux; 0 elsewhere).
fn rss() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap_or_default();
    statm.split_whitespace().nth(1).and_then(|p| p.parse::<u64>().ok()).unwrap_or(0) * 4096
}

/// Every file under `dir` with its size.
fn files(dir: &Path) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            let meta = e.metadata().unwrap();
            if meta.is_dir() {
                stack.push(e.path());
            } else {
                out.insert(e.path().strip_prefix(dir).unwrap().display().to_string(), meta.len());
            }
        }
    }
    out
}

#[test]
fn soak_control_steps_stay_identical_and_flat() {
    let steps: usize = std::env::var("SOAK_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(60);
    // This binary's only test: the cache folder is its own.
    let cache = std::env::temp_dir().join(format!("wt-soak-cache-{}", std::process::id()));
    std::env::set_var("WORLDTOKENS_CACHE", &cache);
    let e = engine(Setup::Features);
    let dir = cache::preset_package("tiny", &mut |_, _| {}).unwrap();
    assert!(dir.starts_with(cache::folder()));
    let policy = Policy::load(e, &dir, DType::BF16).unwrap();
    let views = sample_views();
    let sizes: Vec<(usize, usize)> = views.iter().map(|v| (v.width, v.height)).collect();
    let head = &policy.config().action_head;
    let (state, n) = (vec![0.25f32; head.state_dim], head.action_horizon * head.action_dim);
    let opts = CompileOptions { with_state: head.state_dim > 0, seed: 11, ..CompileOptions::new(&sizes) };
    let mut step = policy.compile(e, &opts).unwrap();
    let fixed: Vec<f32> = (0..n).map(|i| (i as f32 * 0.618).sin()).collect();
    let obs =
        |noise| Observation { images: &views, instruction: "stack the cups", state: Some(&state), noise, prefix: None };

    let first = step.act(e, &obs(Some(&fixed))).unwrap().actions;
    let (counters, cached) = (e.counters(), files(&cache));
    let t0 = Instant::now();
    let (mut rss_warm, mut drawn_last, mut samples) = (0, Vec::new(), Vec::new());
    for i in 1..steps {
        if i == steps / 10 {
            rss_warm = rss();
        }
        if i % (steps / 10).max(1) == 0 {
            samples.push(rss() >> 20);
        }
        if i % 20 == 0 {
            let again = step.act(e, &obs(Some(&fixed))).unwrap().actions;
            assert_eq!(again, first, "step {i}: the same noise gave other actions");
        } else {
            let a = step.act(e, &obs(None)).unwrap().actions;
            assert!(a.iter().all(|v| v.is_finite()), "step {i}");
            assert_ne!(a, drawn_last, "step {i}: the drawn noise repeated");
            drawn_last = a;
        }
    }
    let rss_end = rss();
    let per_step = t0.elapsed().as_secs_f64() * 1e3 / (steps - 1).max(1) as f64;
    eprintln!(
        "soak: {steps} steps, {per_step:.2} ms a step, RSS {:.1} MiB after {} steps -> {:.1} MiB at the end \
         (MiB at each tenth: {samples:?}), counters {:?}",
        rss_warm as f64 / 1048576.0,
        steps / 10,
        rss_end as f64 / 1048576.0,
        e.counters()
    );
    assert_eq!(e.counters(), counters, "control steps created GPU objects");
    // Flat on every driver: Mesa 22's lavapipe compiled a new variant of a kernel, never freed, at
    // every dispatch whose uniforms bound its loops (about 1.8 MiB a step of this preset) until the
    // engine bound the parameters as read-only storage there (`Engine::pipeline`,
    // docs/RELIABILITY.md), which it does not inline.
    let info = &e.gpu.info;
    let measured = (steps - steps / 10) as u64;
    let allowed = 16u64 << 20;
    assert!(
        rss_end <= rss_warm + allowed,
        "resident memory grew from {rss_warm} to {rss_end} bytes over {measured} steps (allowed {allowed}; {})",
        info.driver_info
    );
    assert_eq!(files(&cache), cached, "the cache folder changed during the run");
    drop(step);
    drop(policy);
    std::fs::remove_dir_all(&cache).unwrap();
}
