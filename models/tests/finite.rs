//! A control step never returns actions built from a NaN or an infinity: the GPU flags raised by
//! the norms name the first stage where one appeared (vision tower, language model, adapter, a flow
//! step), in every engine configuration, and the compiled step stays usable after such an error.

mod common;

use common::package::package;
use common::{each, tiny_a_views};
use std::cell::RefCell;
use std::path::Path;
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

/// One compiled step per engine configuration, acting on `states` in turn; the results of the
/// last configuration (every configuration must agree on which steps fail).
fn run(dir: &Path, states: &[&[f32]]) -> Vec<Result<Vec<f32>, ModelError>> {
    let out = RefCell::new(Vec::new());
    each(|e| {
        let policy = Policy::load(e, dir, DType::F32).unwrap();
        let (views, sizes) = tiny_a_views();
        let opts = CompileOptions { with_state: true, ..CompileOptions::new(&sizes) };
        let mut step = policy.compile(e, &opts).unwrap();
        let results: Vec<_> = states
            .iter()
            .map(|&state| {
                let obs =
                    Observation { images: &views, instruction: "stack the cups", state: Some(state), noise: None };
                let r = step.act(e, &obs).map(|c| c.actions);
                eprintln!(
                    "DEBUG {} state {:?}: {:?}",
                    common::config_name(e),
                    &state[..1],
                    r.as_ref().map(|a| a[..3].to_vec())
                );
                r
            })
            .collect();
        let mut prev = out.borrow_mut();
        if !prev.is_empty() {
            let kinds = |v: &[Result<Vec<f32>, ModelError>]| v.iter().map(|r| r.is_ok()).collect::<Vec<_>>();
            assert_eq!(kinds(&prev), kinds(&results), "the configurations disagree");
        }
        *prev = results;
    });
    out.into_inner()
}

fn non_finite_stage(r: &Result<Vec<f32>, ModelError>) -> String {
    match r {
        Err(ModelError::NonFinite(m)) => m.clone(),
        other => panic!("expected a non-finite error, got {other:?}"),
    }
}

const SANE: &[f32] = &[0.1, -0.2, 0.3, 0.0, 0.5];

#[test]
fn an_absurd_state_is_caught_in_the_first_flow_step_and_the_step_stays_usable() {
    let dir = package("finite-state");
    let r = run(&dir, &[SANE, &[3.4e38, 0.0, 0.0, 0.0, 0.0], SANE]);
    let first = r[0].as_ref().expect("sane inputs pass the checks");
    assert!(first.iter().all(|a| a.is_finite()));
    let m = non_finite_stage(&r[1]);
    assert!(m.contains("flow step 0 of 4"), "{m}");
    assert!(r[2].is_ok(), "the flags are cleared every step: {:?}", r[2]);
}

#[test]
fn an_overflowing_vision_tower_is_caught_there() {
    let dir = package("finite-vision");
    set_tensor(&dir.join("model.safetensors"), "model.visual.blocks.0.mlp.linear_fc2.weight", 3.0e38);
    let m = non_finite_stage(&run(&dir, &[SANE])[0]);
    assert!(m.contains("the vision tower"), "{m}");
}

#[test]
fn an_overflowing_language_model_is_caught_at_the_vlm_features() {
    let dir = package("finite-vlm");
    set_tensor(&dir.join("model.safetensors"), "model.language_model.layers.0.mlp.down_proj.weight", 3.0e38);
    let m = non_finite_stage(&run(&dir, &[SANE])[0]);
    assert!(m.contains("the language model"), "{m}");
}

#[test]
fn an_overflowing_adapter_is_caught_at_the_world_tokens() {
    let dir = package("finite-adapter");
    set_tensor(&dir.join("policy.safetensors"), "world_adapter.blocks.1.ffn.fc2.weight", 3.0e38);
    let m = non_finite_stage(&run(&dir, &[SANE])[0]);
    assert!(m.contains("the World Adapter"), "{m}");
}
