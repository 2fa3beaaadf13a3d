//! Real-time chunking's guided flow (docs/REFERENCE.md, "Guided flow") against the PyTorch
//! reference (tests/fixtures/reference_policy.py, `guided_sample`: autograd through the reference
//! head): head-a (interleaved, a state token, 4 steps) and head-b (all cross-attention, 3 steps),
//! each for every schedule at delay 0, 0 < d < P and P = H, β = 5, plus one case at β = 2 (the
//! fixture's `RTC_CASES`, the same noise, encoder and state as the unguided fixture). Checked:
//! every step's correction λ_k·g_k (the vector-Jacobian product on the GPU against autograd's) and
//! the final actions, as max |error| / RMS of the reference, within 1e-4, the bound (f32:
//! the backward pass's reductions reorder what autograd sums; measured at most 1.7e-5 for a
//! correction, 3.2e-6 for the actions, over every case and configuration on lavapipe). The host's
//! weights and guidance schedule against the reference's definitions by value. And the guided step
//! through the whole policy on both architectures (`a_guided_policy_step_on_both_architectures`).

mod common;

use common::{assert_err_over_rms, config_name, each, each_private, f32s, fixture, head_a, head_b};
use worldtokens_engine::DType;
use worldtokens_loader::Checkpoint;
use worldtokens_models::action_expert::{
    guidance_weight, prefix_weights, step_weights, ActionExpert, FlowOptions, Schedule,
};

/// The reference's schedule order (`RTC_SCHEDULES`).
const SCHEDULES: [Schedule; 4] = [Schedule::Exp, Schedule::Linear, Schedule::Ones, Schedule::Zeros];

#[test]
fn the_guided_flow_matches_autograd_through_the_reference() {
    each_private(|e| {
        for (name, cfg, encoder_dim) in [("head-a", head_a(), 48), ("head-b", head_b(), 80)] {
            let (steps, h, a) = (cfg.num_inference_steps, cfg.action_horizon, cfg.action_dim);
            let dir = fixture(&format!("policy/{name}"));
            let ck = std::sync::Arc::new(Checkpoint::open(&dir.join("policy.safetensors")).unwrap());
            let inputs_bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
            let inputs = safetensors::SafeTensors::deserialize(&inputs_bytes).unwrap();
            let rtc_bytes = std::fs::read(dir.join("rtc.safetensors")).unwrap();
            let rtc = safetensors::SafeTensors::deserialize(&rtc_bytes).unwrap();
            let enc = f32s(&inputs.tensor("encoder").unwrap());
            let state = inputs.tensor("state").ok().map(|t| f32s(&t));
            let head = ActionExpert::load(e, &ck, &cfg, encoder_dim, DType::F32).unwrap();
            let et = e.upload("encoder", &[enc.len() / encoder_dim, encoder_dim], &enc).unwrap();
            let mut rec = e.recorder();
            let opts = FlowOptions {
                steps,
                with_state: state.is_some(),
                cache_conditioning: true,
                encoder_mask: None,
                batch: 1,
                guidance: true,
            };
            let io = head.record(&mut rec, &et, &opts).unwrap();
            let gio = io.guidance.as_ref().expect("compiled with guidance");
            let actions = rec.output(&io.actions).unwrap();
            let corrections: Vec<usize> = gio.corrections.iter().map(|c| rec.output(c).unwrap()).collect();
            let graph = rec.finish().unwrap();
            e.write(&io.noise, &f32s(&inputs.tensor("noise").unwrap())).unwrap();
            if let (Some(t), Some(s)) = (&io.state, &state) {
                e.write(t, s).unwrap();
            }
            let mut worst = (0.0f64, 0.0f64);
            let cases = (0..).take_while(|i| rtc.tensor(&format!("case{i}.params")).is_ok()).count();
            assert_eq!(cases, 13, "{name}: the fixture's cases");
            for i in 0..cases {
                let p = f32s(&rtc.tensor(&format!("case{i}.params")).unwrap());
                let (delay, horizon, beta, schedule) =
                    (p[0] as usize, p[1] as usize, p[2] as f64, SCHEDULES[p[3] as usize]);
                e.write(&gio.prefix, &f32s(&rtc.tensor(&format!("case{i}.prev")).unwrap())).unwrap();
                e.write(&gio.weights, &step_weights(schedule, delay, horizon, h, a, steps, beta)).unwrap();
                let out = graph.run().unwrap().outputs;
                let what = format!(
                    "{name} case {i} ({} d={delay} P={horizon} β={beta}) [{}]",
                    schedule.name(),
                    config_name(e)
                );
                for (k, &slot) in corrections.iter().enumerate() {
                    let lambda = guidance_weight(k as f64 / steps as f64, beta) as f32;
                    let want: Vec<f32> = f32s(&rtc.tensor(&format!("case{i}.correction.{k}")).unwrap())
                        .iter()
                        .map(|g| lambda * g)
                        .collect();
                    if want.iter().all(|&v| v == 0.0) {
                        assert!(out[slot].iter().all(|&v| v == 0.0), "{what}: step {k}'s correction should be zero");
                        continue;
                    }
                    let err = assert_err_over_rms(&format!("{what} correction {k}"), &out[slot], &want, 1e-4);
                    worst.0 = worst.0.max(err);
                }
                let want = f32s(&rtc.tensor(&format!("case{i}.actions")).unwrap());
                worst.1 = worst.1.max(assert_err_over_rms(&format!("{what} actions"), &out[actions], &want, 1e-4));
            }
            eprintln!(
                "{name} [{}]: worst correction {:.2e}, worst actions {:.2e} of the RMS",
                config_name(e),
                worst.0,
                worst.1
            );
        }
    });
}

#[test]
fn prefix_weights_and_guidance_follow_their_definitions() {
    // The linear ramp between d = 2 and P = 6 over 8 rows: 1, 1, 4/5 … 1/5, 0, 0.
    let w = prefix_weights(Schedule::Linear, 2, 6, 8);
    let want = [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0];
    assert!(w.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{w:?}");
    // exp maps each ramp value w to w·(eʷ − 1)/(e − 1): 1 stays 1, 0 stays 0.
    let x = prefix_weights(Schedule::Exp, 2, 6, 8);
    for (a, b) in x.iter().zip(&w) {
        assert!((a - b * b.exp_m1() / (std::f64::consts::E - 1.0)).abs() < 1e-12);
    }
    assert_eq!(prefix_weights(Schedule::Ones, 2, 6, 8), [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
    assert_eq!(prefix_weights(Schedule::Zeros, 2, 6, 8), [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    // A delay past the horizon is the horizon.
    assert_eq!(prefix_weights(Schedule::Zeros, 7, 3, 5), [1.0, 1.0, 1.0, 0.0, 0.0]);
    // λ: β at t = 0, (t² + (1 − t)²)/(t(1 − t)) inside, never above β.
    assert_eq!(guidance_weight(0.0, 5.0), 5.0);
    assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
    assert!((guidance_weight(0.25, 5.0) - 0.625 / 0.1875).abs() < 1e-12);
    assert_eq!(guidance_weight(0.75, 2.0), 2.0);
    for s in Schedule::ALL {
        assert_eq!(Schedule::parse(s.name()).unwrap(), s);
    }
    let err = Schedule::parse("cosine").unwrap_err().to_string();
    assert!(err.contains("cosine") && err.contains("exp, linear, ones or zeros"), "{err}");
}

/// The guided step through the whole policy, on both architectures (world_tokens: the adapter's
/// world tokens; qwen_gr00t: the right-padded prompt under its key mask), from robot-unit
/// previous actions: with every weight zero (`zeros` at delay 0) it is the plain step (the guided
/// forward pass runs unfused kernels, so to `F32_BOUND`, or the cooperative configuration's 2e-3
/// where GEMMs of many rows take f16 operands); guided towards the plain chunk shifted by 0.5, its
/// first two rows land far closer to that target; a prefix on a step compiled without guidance is
/// refused, and so is one past the first observation of a batch.
#[test]
fn a_guided_policy_step_on_both_architectures() {
    use common::package::{baseline_package, package};
    use worldtokens_models::policy::{CompileOptions, Observation, Policy, Prefix};
    each(|e| {
        let bound = if config_name(e) == "cooperative" { 2e-3 } else { common::F32_BOUND };
        for dir in [package("guided-policy"), baseline_package("guided-policy-baseline")] {
            let policy = Policy::load(e, &dir, worldtokens_engine::DType::F32).unwrap();
            let arch = format!("{:?} [{}]", policy.config().architecture, config_name(e));
            let hs = &policy.config().action_head;
            let (h, a, state_dim) = (hs.action_horizon, hs.action_dim, hs.state_dim);
            let (views, sizes) = common::tiny_a_views();
            let opts =
                CompileOptions { max_instruction_tokens: 24, with_state: state_dim > 0, ..CompileOptions::new(&sizes) };
            let mut plain = policy.compile(e, &opts).unwrap();
            let mut guided = policy.compile(e, &CompileOptions { guidance: true, ..opts.clone() }).unwrap();
            let state: Vec<f32> = (0..state_dim).map(|i| 0.1 * i as f32).collect();
            let noise: Vec<f32> = (0..h * a).map(|i| ((i * 7) % 13) as f32 / 6.5 - 1.0).collect();
            let obs = Observation {
                images: &views,
                instruction: "stack the cups",
                state: (state_dim > 0).then_some(&state[..]),
                noise: Some(&noise),
                prefix: None,
            };
            let base = plain.act(e, &obs).unwrap().actions;
            fn prefix(actions: &[f32], delay: usize, horizon: usize, schedule: Schedule) -> Prefix<'_> {
                Prefix { actions, delay, horizon, schedule, max_guidance: 5.0, statistics: None }
            }
            let zero = Observation { prefix: Some(prefix(&base, 0, h, Schedule::Zeros)), ..obs };
            assert_err_over_rms(&format!("{arch}: zero weights"), &guided.act(e, &zero).unwrap().actions, &base, bound);
            let target: Vec<f32> = base.iter().map(|x| x + 0.5).collect();
            let pulled = Observation { prefix: Some(prefix(&target[..6 * a], 2, 6, Schedule::Linear)), ..obs };
            let got = guided.act(e, &pulled).unwrap().actions;
            let gap = |v: &[f32]| v[..2 * a].iter().zip(&target).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(gap(&got) < 0.2 * gap(&base), "{arch}: guided {} vs plain {}", gap(&got), gap(&base));
            let err = plain.act(e, &pulled).unwrap_err().to_string();
            assert!(err.contains("compiled with guidance"), "{arch}: {err}");
            let mut batched = policy.compile(e, &CompileOptions { batch: 2, ..opts.clone() }).unwrap();
            let err = batched.act_batch(e, &[obs, pulled]).unwrap_err().to_string();
            assert!(err.contains("observation 1") && err.contains("one observation per step"), "{arch}: {err}");
        }
    });
}
