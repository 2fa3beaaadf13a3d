//! The engines the GPU tests run on: one adapter, in the four configurations the README promises.
//!
//! * `features`: the adapter's optional features on (on lavapipe: f16, subgroups, timestamps);
//! * `fallback`: every optional feature forced off, so each fallback runs;
//! * `unchecked`: features on, shader modules created without wgpu's runtime checks, the path a
//!   release build takes (`DeviceOptions::unchecked_shaders`; tests are debug builds);
//! * `hardware kernels`: features on, with the kernels hardware GPUs get (`Tuning::HARDWARE`:
//!   the tiled GEMM, flash attention and the fusions only they have), so a software adapter
//!   tests the GPU path's numbers too.
//! * `cooperative`: the hardware kernels with every tiled GEMM (any row count) on the
//!   cooperative-matrix path. Not in a plain run: only where the adapter has cooperative
//!   matrices, selected with `WORLDTOKENS_TEST_SETUPS=cooperative` (`.ci/run` runs it on lavapipe
//!   with the emulation layer loaded, in a run of its own).
//!
//! All but `features` read the kernels' parameters from a storage binding
//! (`ParamsBinding::Storage`); `features` binds them as the adapter's default does (inlined as
//! constants on llvmpipe). The uniform binding hardware adapters get is run on its own
//! (`engine/tests/graph.rs`): on llvmpipe every dispatch whose uniform values changed compiles
//! anew, which made the hardware configuration's tests several times slower with it.
//!
//! The adapter: `WORLDTOKENS_TEST_ADAPTER` (a name substring) if set; else the default adapter if
//! `WORLDTOKENS_TEST_HARDWARE` is set; else the software adapter when one exists (CI: lavapipe),
//! otherwise the default one. The CLI tests select the same adapter and configuration with the
//! binary's flags (`Setup::cli_args`).

use std::sync::OnceLock;
use worldtokens_engine::device::{select_adapter, OPTIONAL_FEATURES};
use worldtokens_engine::tuning::GemmPath;
use worldtokens_engine::{wgpu, Autotune, DeviceOptions, Engine, ParamsBinding, Tuning};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setup {
    Features,
    Fallback,
    Unchecked,
    Hardware,
    /// The hardware kernels with the tiled GEMM on its cooperative-matrix path; only where the
    /// adapter has cooperative matrices (on lavapipe: with the emulation layer loaded, as
    /// `.ci/run` does in a run of its own).
    Cooperative,
}

impl Setup {
    /// The configurations a plain `cargo test` runs.
    pub const ALL: [Setup; 4] = [Setup::Features, Setup::Fallback, Setup::Unchecked, Setup::Hardware];
    const NAMED: [Setup; 5] = [Setup::Features, Setup::Fallback, Setup::Unchecked, Setup::Hardware, Setup::Cooperative];

    /// The configurations of this run: `WORLDTOKENS_TEST_SETUPS` (a comma-separated list of
    /// `features`, `fallback`, `unchecked`, `hardware`, `cooperative`) if set, else [`Setup::ALL`].
    pub fn active() -> &'static [Setup] {
        static ACTIVE: OnceLock<Vec<Setup>> = OnceLock::new();
        ACTIVE.get_or_init(|| match std::env::var("WORLDTOKENS_TEST_SETUPS") {
            Ok(list) if !list.trim().is_empty() => list
                .split(',')
                .map(|w| {
                    let w = w.trim();
                    *Setup::NAMED.iter().find(|s| s.key() == w).unwrap_or_else(|| {
                        panic!("WORLDTOKENS_TEST_SETUPS: unknown configuration `{w}` (features, fallback, unchecked, hardware, cooperative)")
                    })
                })
                .collect(),
            _ => Setup::ALL.to_vec(),
        })
    }

    /// The configuration's word in `WORLDTOKENS_TEST_SETUPS`.
    pub fn key(self) -> &'static str {
        match self {
            Setup::Features => "features",
            Setup::Fallback => "fallback",
            Setup::Unchecked => "unchecked",
            Setup::Hardware => "hardware",
            Setup::Cooperative => "cooperative",
        }
    }
    /// What the CLI binary can select with its flags (a debug binary has no unchecked path).
    pub const CLI: [Setup; 2] = [Setup::Features, Setup::Fallback];

    pub fn name(self) -> &'static str {
        match self {
            Setup::Features => "features",
            Setup::Fallback => "fallback",
            Setup::Unchecked => "unchecked shaders",
            Setup::Hardware => "hardware kernels",
            Setup::Cooperative => "cooperative",
        }
    }

    pub fn options(self) -> DeviceOptions {
        DeviceOptions {
            no_optional_features: self == Setup::Fallback,
            unchecked_shaders: self == Setup::Unchecked,
            // The fixed table, whatever WORLDTOKENS_TUNE says: each configuration's kernels are
            // the ones it names (engine/tests/tuner.rs tests the tuner).
            autotune: Some(Autotune::Off),
            // Only `features` binds the parameters the adapter's way (inlined per dispatch on
            // llvmpipe); the others read them from storage. The per-shape compiles of inlining
            // (each test shape is a new pipeline) are paid once, not four times.
            params: (self != Setup::Features).then_some(ParamsBinding::Storage),
            ..adapter()
        }
    }

    /// The `worldtokens` flags that select the same adapter and configuration.
    pub fn cli_args(self) -> Vec<String> {
        assert!(
            !matches!(self, Setup::Unchecked | Setup::Hardware | Setup::Cooperative),
            "the CLI tests run a debug binary with its adapter's tuning: no unchecked shader path, no other kernels"
        );
        let a = adapter();
        let mut args = Vec::new();
        if a.software {
            args.push("--software".to_string());
        }
        if let Some(name) = a.adapter_name {
            args.extend(["--adapter".to_string(), name]);
        }
        if self == Setup::Fallback {
            args.push("--no-optional-features".to_string());
        }
        args
    }
}

/// The `worldtokens` binary at `bin` (a CLI test's `env!("CARGO_BIN_EXE_worldtokens")`) on the
/// tests' adapter, in `setup`.
pub fn command(bin: &str, setup: Setup) -> std::process::Command {
    let mut c = std::process::Command::new(bin);
    c.args(setup.cli_args());
    c
}

/// The adapter part of the options (see the module documentation).
fn adapter() -> DeviceOptions {
    static CHOICE: OnceLock<DeviceOptions> = OnceLock::new();
    CHOICE
        .get_or_init(|| {
            if let Ok(name) = std::env::var("WORLDTOKENS_TEST_ADAPTER") {
                return DeviceOptions { adapter_name: Some(name), ..Default::default() };
            }
            let software = DeviceOptions { software: true, ..Default::default() };
            if std::env::var_os("WORLDTOKENS_TEST_HARDWARE").is_some() || select_adapter(&software).is_err() {
                return DeviceOptions::default();
            }
            software
        })
        .clone()
}

pub struct Config {
    pub setup: Setup,
    pub engine: Engine,
}

impl Config {
    pub fn name(&self) -> &'static str {
        self.setup.name()
    }
}

/// Open one configuration and check that it is what it claims: the fallback enables nothing, the
/// others every optional feature the adapter has, and on lavapipe that includes f16, subgroups
/// and timestamps (or the subgroup kernels would silently never run). Panics (failing the test)
/// with install instructions when no adapter exists.
pub fn open(setup: Setup) -> Config {
    let mut engine = Engine::new(&setup.options()).unwrap_or_else(|e| panic!("GPU tests need an adapter: {e}"));
    if setup == Setup::Hardware {
        engine.tuning = Tuning::HARDWARE;
    }
    if setup == Setup::Cooperative {
        let coop = GemmPath::coop_for(&engine.caps).unwrap_or_else(|| {
            panic!(
                "the cooperative configuration needs an adapter with cooperative matrices; {} has none \
                 (on lavapipe, load the emulation layer: VK_LAYER_PATH and VK_INSTANCE_LAYERS, as .ci/run does)",
                engine.gpu.describe()
            )
        });
        engine.tuning = Tuning { tiled: Some(coop), tiled_min_rows: 1, ..Tuning::HARDWARE };
    }
    let gpu = &engine.gpu;
    if setup == Setup::Fallback {
        assert!(gpu.features.is_empty(), "the fallback configuration enabled {:?}", gpu.features);
        assert!(!engine.caps.subgroups && !engine.caps.timestamps);
    } else {
        assert_eq!(gpu.features, gpu.adapter_features & OPTIONAL_FEATURES, "optional features left off");
        if gpu.info.driver.contains("llvmpipe") {
            let want = wgpu::Features::SUBGROUP | wgpu::Features::SHADER_F16 | wgpu::Features::TIMESTAMP_QUERY;
            assert!(gpu.features.contains(want), "lavapipe without {:?}: got {:?}", want, gpu.features);
            assert!(engine.caps.subgroups && engine.caps.timestamps_in_passes);
        }
    }
    assert_eq!(engine.unchecked_shaders, setup == Setup::Unchecked || !cfg!(debug_assertions));
    Config { setup, engine }
}

/// The configurations of this run ([`Setup::active`]), shared by every test of the binary.
pub fn configs() -> &'static [Config] {
    static CONFIGS: OnceLock<Vec<Config>> = OnceLock::new();
    CONFIGS.get_or_init(|| Setup::active().iter().map(|&s| open(s)).collect())
}

/// The shared engine of one configuration.
pub fn engine(setup: Setup) -> &'static Engine {
    static OTHERS: OnceLock<std::sync::Mutex<Vec<&'static Config>>> = OnceLock::new();
    if let Some(c) = configs().iter().find(|c| c.setup == setup) {
        return &c.engine;
    }
    // A configuration outside this run's (a test that compares with it): opened once, kept.
    let mut others = OTHERS.get_or_init(Default::default).lock().unwrap();
    if let Some(c) = others.iter().find(|c| c.setup == setup) {
        return &c.engine;
    }
    let c: &'static Config = Box::leak(Box::new(open(setup)));
    others.push(c);
    &c.engine
}

fn run_in(c: &Config, f: &impl Fn(&Engine)) {
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&c.engine)));
    if let Err(e) = r {
        eprintln!("failed in configuration `{}` on {}", c.name(), c.engine.gpu.describe());
        std::panic::resume_unwind(e);
    }
}

/// Run `f` once per configuration on the shared engines.
pub fn each(f: impl Fn(&Engine)) {
    for c in configs() {
        run_in(c, &f);
    }
}

/// Run `f` once per configuration that differs in its device, not its tuning (all but `hardware
/// kernels`): for tests that pick every kernel path themselves, which that configuration would
/// only repeat.
pub fn each_device(f: impl Fn(&Engine)) {
    for c in configs().iter().filter(|c| c.setup != Setup::Hardware) {
        run_in(c, &f);
    }
}

/// Which configuration an engine was opened in, from what it enabled (for messages).
pub fn config_name(e: &Engine) -> &'static str {
    if matches!(e.tuning.tiled, Some(GemmPath::Coop { .. })) {
        Setup::Cooperative.name()
    } else if e.tuning.flash && e.gpu.info.device_type == wgpu::DeviceType::Cpu {
        Setup::Hardware.name()
    } else if e.gpu.features.is_empty() && !(e.gpu.adapter_features & OPTIONAL_FEATURES).is_empty() {
        Setup::Fallback.name()
    } else if e.unchecked_shaders && cfg!(debug_assertions) {
        Setup::Unchecked.name()
    } else {
        Setup::Features.name()
    }
}

/// Run `f` once per configuration on engines of its own, for tests that count created objects
/// (tests of one binary run in parallel and would otherwise see each other's objects).
pub fn each_private(f: impl Fn(&Engine)) {
    for &s in Setup::active() {
        run_in(&open(s), &f);
    }
}

/// Whether a test runs `variant` (of `variants` kernel variants: 0 the engine's own choice, the
/// others forced ones) of its case number `case` on this engine: every variant in `features`;
/// in `unchecked shaders` one variant per case, cycling with the case (so each runs there in a
/// test with as many cases as variants), because without bounds checks llvmpipe compiles the
/// attention kernels up to ten times slower (the flash kernel 12–20 s a variant), and that
/// configuration's two variants a case were 300 of the attention test's 405 s cold; in the
/// others the engine's choice and one forced variant per case, cycling with the case, so each
/// forced variant still runs in every configuration. Each variant of a case is a specialization
/// of its own, and on llvmpipe a compile of 0.5–5 s (docs/DESIGN.md, "Testing").
pub fn runs_variant(e: &Engine, case: usize, variant: usize, variants: usize) -> bool {
    match config_name(e) {
        n if n == Setup::Features.name() => true,
        n if n == Setup::Unchecked.name() => variant == case % variants.max(1),
        _ => variant == 0 || variant == 1 + case % (variants - 1).max(1),
    }
}
