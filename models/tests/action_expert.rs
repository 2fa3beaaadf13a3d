//! The DiT action expert and its Euler loop against the PyTorch reference written from
//! docs/REFERENCE.md §8–§9 (tests/fixtures/reference_policy.py): the interleaved variant with a
//! state token over 4 steps, and the legacy all-cross variant without state over 3 steps; every
//! step's velocity and the final actions, and the actions for 1, 2, 5 and 8 steps. Error:
//! max |engine − reference| / RMS of the reference (`err_over_rms`); bounds: f32 `F32_BOUND`; bf16
//! 1.9e-2, measured at most 1.47e-2 (head-a's velocities; its actions 6.0e-3, head-b's 9.3e-3 and
//! 3.8e-3), the same in every configuration since it is the weights' bf16 rounding: 1.3×.
//! Replaying the compiled step creates nothing, and the cached conditioning gives exactly what
//! recomputing it every step gives (the same kernels on the same inputs; measured identical).

mod common;

use common::{assert_err_over_rms, config_name, each, each_private, f32s, fixture, head_a, head_b, F32_BOUND};
use worldtokens_engine::DType;
use worldtokens_loader::policy::HeadSizes;
use worldtokens_loader::Checkpoint;
use worldtokens_models::action_expert::{ActionExpert, FlowOptions};

#[test]
fn action_expert_matches_reference() {
    each_private(|e| {
        for (name, cfg, encoder_dim) in [("head-a", head_a(), 48), ("head-b", head_b(), 80)] {
            let steps = cfg.num_inference_steps;
            let dir = fixture(&format!("policy/{name}"));
            let ck = std::sync::Arc::new(Checkpoint::open(&dir.join("policy.safetensors")).unwrap());
            let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
            let want = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let enc = f32s(&want.tensor("encoder").unwrap());
            let state = want.tensor("state").ok().map(|t| f32s(&t));
            for (dtype, bound) in [(DType::F32, F32_BOUND), (DType::BF16, 1.9e-2)] {
                let head = ActionExpert::load(e, &ck, &cfg, encoder_dim, dtype).unwrap();
                let et = e.upload("encoder", &[enc.len() / encoder_dim, encoder_dim], &enc).unwrap();
                let mut rec = e.recorder();
                let opts = FlowOptions {
                    steps,
                    with_state: state.is_some(),
                    cache_conditioning: true,
                    encoder_mask: None,
                    batch: 1,
                    guidance: false,
                };
                let io = head.record(&mut rec, &et, &opts).unwrap();
                let outs: Vec<usize> =
                    io.velocities.iter().chain([&io.actions]).map(|t| rec.output(t).unwrap()).collect();
                let graph = rec.finish().unwrap();
                e.write(&io.noise, &f32s(&want.tensor("noise").unwrap())).unwrap();
                if let (Some(t), Some(s)) = (&io.state, &state) {
                    e.write(t, s).unwrap();
                }
                let before = e.counters();
                let mut first: Option<Vec<Vec<f32>>> = None;
                for _ in 0..2 {
                    let r = graph.run().unwrap();
                    for (k, o) in outs.iter().enumerate() {
                        let key = if k < steps { format!("velocity.{k}") } else { "actions".to_string() };
                        let what = format!("{name} {} [{}] {key}", dtype.name(), config_name(e));
                        assert_err_over_rms(&what, &r.outputs[*o], &f32s(&want.tensor(&key).unwrap()), bound);
                    }
                    match &first {
                        None => first = Some(r.outputs.clone()),
                        Some(f) => assert_eq!(f, &r.outputs, "a replay of the control step differs"),
                    }
                }
                assert_eq!(e.counters(), before, "the control step created GPU objects");
                if dtype != DType::F32 {
                    continue;
                }
                // Other step counts, each compiled both with the cached conditioning and recomputing it
                // in every step: both match the reference, and each other to float rounding.
                for n in [1, 2, 5, 8] {
                    let mut results = Vec::new();
                    for cache in [true, false] {
                        let mut rec = e.recorder();
                        let opts = FlowOptions { steps: n, cache_conditioning: cache, ..opts };
                        let io = head.record(&mut rec, &et, &opts).unwrap();
                        let out = rec.output(&io.actions).unwrap();
                        let graph = rec.finish().unwrap();
                        e.write(&io.noise, &f32s(&want.tensor("noise").unwrap())).unwrap();
                        if let (Some(t), Some(s)) = (&io.state, &state) {
                            e.write(t, s).unwrap();
                        }
                        let got = graph.run().unwrap().outputs[out].clone();
                        let what = format!("{name} {n} steps (cached {cache}) [{}]", config_name(e));
                        assert_err_over_rms(
                            &what,
                            &got,
                            &f32s(&want.tensor(&format!("actions.steps{n}")).unwrap()),
                            bound,
                        );
                        results.push(got);
                    }
                    assert_eq!(results[1], results[0], "{name} {n} steps [{}]: uncached vs cached", config_name(e));
                }
            }
        }
    });
}

#[test]
fn mismatched_variant_and_state_are_refused() {
    each(|e| {
        let dir = fixture("policy/head-a");
        let ck = std::sync::Arc::new(Checkpoint::open(&dir.join("policy.safetensors")).unwrap());
        let cfg = head_a();
        // The fixture's cross blocks read 48-wide tokens; claim 64.
        let err = ActionExpert::load(e, &ck, &cfg, 64, DType::F32).err().unwrap().to_string();
        assert!(err.contains("to_k") && err.contains("(48, 64)"), "{err}");
        let cfg = HeadSizes { state_dim: 0, ..cfg };
        let head = ActionExpert::load(e, &ck, &cfg, 48, DType::F32).expect("a policy may ignore its state encoder");
        let enc = e.zeros("encoder", &[3, 48]).unwrap();
        let opts = FlowOptions {
            steps: 4,
            with_state: true,
            cache_conditioning: true,
            encoder_mask: None,
            batch: 1,
            guidance: false,
        };
        let err = head.record(&mut e.recorder(), &enc, &opts).err().unwrap().to_string();
        assert!(err.contains("no state encoder"), "{err}");
    });
}
