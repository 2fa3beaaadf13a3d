//! The dispatch budget of a control step. Every dispatch waits behind a barrier for the one before
//! it, so on a large GPU a step of small kernels is bound by their count; the `full` preset's step
//! must stay within 700 (issue 11's budget, docs/BENCHMARKS.md). Counted on the preset's structure
//! twin (the same layers at tiny widths: `presets::structure_twin`), which records the same
//! dispatches, so no gigabytes of weights are needed.

use worldtokens_engine::DType;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::policy::{CompileOptions, Policy};
use worldtokens_models::presets::{structure_twin, synth_package};
use worldtokens_test_support::engines::{engine, Setup};

/// Dispatches per control step of preset `name` (two 224×224 views, cached conditioning).
fn dispatches(name: &str) -> usize {
    let e = engine(Setup::Features);
    let twin = structure_twin(name).unwrap();
    let dir = std::env::temp_dir().join(format!("wt-dispatches-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    synth_package(&twin, &dir, 0, StoreDtype::F32, &mut |_, _| {}).unwrap();
    let policy = Policy::load(e, &dir, DType::F32).unwrap();
    let head = &policy.config().action_head;
    let opts = CompileOptions { with_state: head.state_dim > 0, ..CompileOptions::new(&[(224, 224), (224, 224)]) };
    let stats = policy.compile(e, &opts).unwrap().stats();
    std::fs::remove_dir_all(&dir).unwrap();
    eprintln!("{name}: {stats:?}");
    stats.dispatches
}

#[test]
fn a_full_control_step_fits_the_dispatch_budget() {
    let n = dispatches("full");
    assert!(n <= 700, "a control step of `full` records {n} dispatches; the budget is 700");
}
