//! Shared test support: one engine per configuration (the adapter's optional features on, and all
//! forced off so every fallback runs) and tolerance checks. Seeded inputs come from
//! `worldtokens_engine::rng::SplitMix64`.
#![allow(dead_code)]

use std::sync::OnceLock;
use worldtokens_engine::{DeviceOptions, Engine};

pub struct Config {
    pub name: &'static str,
    pub engine: Engine,
}

/// The adapter the tests run on: `WORLDTOKENS_TEST_ADAPTER` (a name substring) if set, otherwise
/// the software adapter when one exists (CI: lavapipe), otherwise the default adapter.
fn options(no_optional_features: bool) -> DeviceOptions {
    let name = std::env::var("WORLDTOKENS_TEST_ADAPTER").ok();
    let software = name.is_none() && std::env::var("WORLDTOKENS_TEST_HARDWARE").is_err();
    DeviceOptions { adapter_name: name, software, no_optional_features, ..Default::default() }
}

/// Opens one configuration. Panics (failing the test) with install instructions when no adapter exists.
fn open(name: &'static str, no_optional_features: bool) -> Config {
    match Engine::new(&options(no_optional_features)) {
        Ok(engine) => Config { name, engine },
        Err(e) => panic!("GPU tests need an adapter: {e}"),
    }
}

/// Both configurations, shared by every test of the binary.
pub fn configs() -> &'static [Config] {
    static CONFIGS: OnceLock<Vec<Config>> = OnceLock::new();
    CONFIGS.get_or_init(|| vec![open("features", false), open("fallback", true)])
}

fn run_in(c: &Config, f: &impl Fn(&Engine)) {
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&c.engine)));
    if let Err(e) = r {
        eprintln!("failed in configuration `{}` on {}", c.name, c.engine.gpu.describe());
        std::panic::resume_unwind(e);
    }
}

/// Run `f` once per configuration on the shared engines.
pub fn each(f: impl Fn(&Engine)) {
    for c in configs() {
        run_in(c, &f);
    }
}

/// Run `f` once per configuration on engines of its own, for tests that count created objects
/// (tests of one binary run in parallel and would otherwise see each other's objects).
pub fn each_private(f: impl Fn(&Engine)) {
    for (name, off) in [("features", false), ("fallback", true)] {
        run_in(&open(name, off), &f);
    }
}

/// Assert |got − want| ≤ bound(i) everywhere (NaN fails), reporting the worst element.
pub fn assert_close(what: &str, got: &[f32], want: &[f64], bound: impl Fn(usize) -> f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f64, 0.0f64);
    for i in 0..got.len() {
        let err = (got[i] as f64 - want[i]).abs();
        let b = bound(i);
        // Written so that a NaN error fails too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(err <= b) {
            panic!("{what}: element {i}: got {} want {} (|err| {err:e} > bound {b:e})", got[i], want[i]);
        }
        if err / b > worst.1 {
            worst = (i, err / b, err);
        }
    }
}

/// Absolute-or-relative bound: |err| ≤ atol + rtol·|want|.
pub fn assert_allclose(what: &str, got: &[f32], want: &[f64], atol: f64, rtol: f64) {
    assert_close(what, got, want, |i| atol + rtol * want[i].abs());
}
