//! A control step never returns actions built from a NaN or an infinity: the GPU flags raised by
//! the norms name the first stage where one appeared (vision tower, language model, adapter, a flow
//! step), in every engine configuration, and the compiled step stays usable after such an error.

mod common;

use common::package::package;
use common::{each, tiny_a_views};
use std::path::Path;
use std::sync::Mutex;
use worldtokens_engine::DType;
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};
use worldtokens_loader::Checkpoint;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};
use worldtokens_models::ModelError;

/// Rewrite `file` with every element of tensor `name` set to `value` (finite, so the package
/// loads: the weights are absurd, not broken).
fn set_tensor(file: &Path, name: &str, value: f32) {
    let ck = Checkpoint::open(file).unwrap();
    let specs: Vec<Spec> = ck
        .names()
        .iter()
        .map(|n| Spec { name: n.to_string(), shape: ck.get(n).unwrap().shape.to_vec(), dtype: StoreDtype::F32 })
        .collect();
    let values: Vec<Vec<f32>> = ck
        .names()
        .iter()
        .map(|n| {
            let v = ck.get(n).unwrap().to_f32().unwrap();
            if *n == name {
                vec![value; v.len()]
            } else {
                v
            }
        })
        .collect();
    assert!(ck.contains(name), "{name} is not in {}", file.display());
    drop(ck);
    let tmp = file.with_extension("rewritten");
    let mut w = Writer::create(&tmp, specs, &[]).unwrap();
    for v in &values {
        w.write_next(v).unwrap();
    }
    w.finish().unwrap();
    std::fs::rename(&tmp, file).unwrap();
}

/// Each configuration's name and its steps' results.
type Runs = Vec<(&'static str, Vec<Result<Vec<f32>, ModelError>>)>;

/// One compiled step per engine configuration, acting on `states` in turn: each configuration's
/// results (the tests hold every configuration to the same expectations).
fn run(dir: &Path, states: &[&[f32]]) -> Runs {
    let out = Mutex::new(Vec::new());
    each(|e| {
        let policy = Policy::load(e, dir, DType::F32).unwrap();
        let (views, sizes) = tiny_a_views();
        let opts = CompileOptions { with_state: true, ..CompileOptions::new(&sizes) };
        let mut step = policy.compile(e, &opts).unwrap();
        let results: Vec<_> = states
            .iter()
            .map(|&state| {
                let obs = Observation {
                    images: &views,
                    instruction: "stack the cups",
                    state: Some(state),
                    noise: None,
                    prefix: None,
                };
                step.act(e, &obs).map(|c| c.actions)
            })
            .collect();
        out.lock().unwrap().push((common::config_name(e), results));
    });
    out.into_inner().unwrap()
}

/// The message of the non-finite error each configuration gave for the step at `index`.
fn non_finite_stages(runs: &Runs, index: usize) -> Vec<String> {
    runs.iter()
        .map(|(config, r)| match &r[index] {
            Err(ModelError::NonFinite(m)) => format!("[{config}] {m}"),
            other => panic!("[{config}] expected a non-finite error, got {other:?}"),
        })
        .collect()
}

/// Every configuration's error for the step at `index` names `stage`.
fn caught_in(runs: &Runs, index: usize, stage: &str) {
    for m in non_finite_stages(runs, index) {
        assert!(m.contains(stage), "{m}");
    }
}

const SANE: &[f32] = &[0.1, -0.2, 0.3, 0.0, 0.5];

#[test]
fn an_absurd_state_is_caught_in_the_first_flow_step_and_the_step_stays_usable() {
    let dir = package("finite-state");
    let runs = run(&dir, &[SANE, &[3.4e38, 0.0, 0.0, 0.0, 0.0], SANE]);
    assert_eq!(runs.len(), 4, "every configuration ran");
    for (config, r) in &runs {
        let first = r[0].as_ref().unwrap_or_else(|e| panic!("[{config}] sane inputs must pass the checks: {e}"));
        assert!(first.iter().all(|a| a.is_finite()));
        assert!(r[2].is_ok(), "[{config}] the flags are cleared every step: {:?}", r[2]);
    }
    caught_in(&runs, 1, "flow step 0 of 4");
}

#[test]
fn an_overflowing_vision_tower_is_caught_there() {
    let dir = package("finite-vision");
    set_tensor(&dir.join("model.safetensors"), "model.visual.blocks.0.mlp.linear_fc2.weight", 3.0e38);
    caught_in(&run(&dir, &[SANE]), 0, "the vision tower");
}

#[test]
fn an_overflowing_language_model_is_caught_at_the_vlm_features() {
    let dir = package("finite-vlm");
    set_tensor(&dir.join("model.safetensors"), "model.language_model.layers.0.mlp.down_proj.weight", 3.0e38);
    caught_in(&run(&dir, &[SANE]), 0, "the language model");
}

#[test]
fn an_overflowing_adapter_is_caught_at_the_world_tokens() {
    let dir = package("finite-adapter");
    set_tensor(&dir.join("policy.safetensors"), "world_adapter.blocks.1.ffn.fc2.weight", 3.0e38);
    caught_in(&run(&dir, &[SANE]), 0, "the World Adapter");
}
