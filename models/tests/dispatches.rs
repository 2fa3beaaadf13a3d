//! The dispatch budget of a control step. Every dispatch waits behind a barrier for the one before
//! it, so on a large GPU a step of small kernels is bound by their count. Counted on the `full`
//! preset's structure twin (the same layers at tiny widths: `presets::structure_twin`), which
//! records the same dispatches, so no gigabytes of weights are needed; with the hardware tuning
//! (tiled GEMM, flash attention with q/k norm and RoPE fused) that GPUs get, and the software
//! tuning this adapter gets. Budgets: docs/BENCHMARKS.md, "Dispatches per control step".

use worldtokens_engine::{DType, Engine, Tuning};
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::policy::{CompileOptions, Policy};
use worldtokens_models::tools::presets::{structure_twin, synth_package};
use worldtokens_test_support::engines::Setup;

/// Dispatches per control step of preset `name` (two 224×224 views, cached conditioning) on an
/// engine with `tuning`.
fn dispatches(name: &str, tuning: Tuning) -> usize {
    let mut e = Engine::new(&Setup::Features.options()).unwrap();
    e.tuning = tuning;
    let twin = structure_twin(name).unwrap();
    let dir = std::env::temp_dir().join(format!("wt-dispatches-{name}-{}-{}", std::process::id(), tuning.flash));
    let _ = std::fs::remove_dir_all(&dir);
    synth_package(&twin, &dir, 0, StoreDtype::F32, &mut |_, _| {}).unwrap();
    let policy = Policy::load(&e, &dir, DType::F32).unwrap();
    let head = &policy.config().action_head;
    let opts = CompileOptions { with_state: head.state_dim > 0, ..CompileOptions::new(&[(224, 224), (224, 224)]) };
    let stats = policy.compile(&e, &opts).unwrap().stats();
    std::fs::remove_dir_all(&dir).unwrap();
    eprintln!("{name} ({}): {stats:?}", if tuning.flash { "hardware tuning" } else { "software tuning" });
    stats.dispatches
}

#[test]
fn a_full_control_step_fits_the_dispatch_budget() {
    // At most 700 on a GPU (issue 11; 1,425 before the fusions). The software tuning keeps the
    // pre-layer norms, RoPE and the DiT's q projections as dispatches of their own (on lavapipe
    // they are faster that way: `Tuning::fuse_norms`, `Tuning::flash`); its bound holds what it
    // reaches.
    let gpu = dispatches("full", Tuning::HARDWARE);
    assert!(
        gpu <= 700,
        "a control step of `full` with the hardware tuning records {gpu} dispatches; the budget is 700"
    );
    let software = dispatches("full", Tuning::SOFTWARE);
    assert!(software <= 1054, "a control step of `full` with the software tuning records {software} dispatches");
    assert!(gpu < software, "the hardware tuning's fused attention saves no dispatch ({gpu} vs {software})");
}
