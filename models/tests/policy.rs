//! The Policy API on a package assembled from the fixtures (tiny-a's Qwen3-VL, adapter-a, head-a):
//! compiled once with room for 16 instruction tokens (so the prompt is right-padded), `act` gives
//! the chained references' actions (the padding changes nothing), un-normalizes with the dataset
//! statistics, refuses bad observations clearly and stays usable after an error, and a control
//! step creates no GPU object.

mod common;

use common::package::{baseline_package, package};
use common::{
    assert_allclose, assert_err_over_rms, config_name, each, each_private, f32s, fixture, tiny_a_views, Setup,
    F32_BOUND,
};
use worldtokens_engine::DType;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};

#[test]
fn act_matches_the_references_and_handles_bad_input() {
    each_private(|e| {
        let dir = package("act");
        let policy = Policy::load(e, &dir, DType::F32).unwrap();
        let (views, sizes) = tiny_a_views();
        let opts =
            CompileOptions { max_instruction_tokens: 16, with_state: true, seed: 42, ..CompileOptions::new(&sizes) };
        let mut compiled = policy.compile(e, &opts).unwrap();
        let want_bytes = std::fs::read(fixture("policy/end-to-end/expected.safetensors")).unwrap();
        let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
        let (noise, state) = (f32s(&want.tensor("noise").unwrap()), f32s(&want.tensor("state").unwrap()));
        let obs = Observation {
            images: &views,
            instruction: "put the black bowl on the plate",
            state: Some(&state),
            noise: Some(&noise),
            prefix: None,
        };

        let before = e.counters();
        let chunk = compiled.act(e, &obs).unwrap();
        assert_eq!(e.counters(), before, "a control step created GPU objects");
        let what = format!("act [{}] normalized actions", config_name(e));
        assert_err_over_rms(&what, &chunk.normalized, &f32s(&want.tensor("actions").unwrap()), F32_BOUND);
        // The statistics map dims 3..6 from [-2, 2] (×2) and leave the others ([-1, 1]; dim 6 unmasked).
        let unnormalized: Vec<f32> = chunk
            .normalized
            .iter()
            .enumerate()
            .map(|(i, n)| if (3..6).contains(&(i % 7)) { 2.0 * n } else { *n })
            .collect();
        assert_allclose("un-normalized actions", &chunk.actions, &unnormalized, 1e-6, 0.0);

        // Bad observations: clear errors, and the compiled policy keeps working.
        let one = [views[0].clone()];
        let nan_state = [f32::NAN; 5];
        let long = "pick ".repeat(40);
        let bad: Vec<(Observation, &str)> = vec![
            (Observation { images: &one, ..obs }, "compiled for 2 cameras"),
            (Observation { state: Some(&state[..3]), ..obs }, "state has 3 values"),
            (Observation { state: Some(&nan_state), ..obs }, "NaN"),
            (Observation { state: None, ..obs }, "compiled with a state"),
            (Observation { instruction: &long, ..obs }, "compiled for at most 16"),
            (Observation { noise: Some(&noise[..5]), ..obs }, "noise has 5 values"),
        ];
        for (o, says) in bad {
            let msg = compiled.act(e, &o).unwrap_err().to_string();
            assert!(msg.contains(says), "{says}: {msg}");
        }
        let swapped = [views[1].clone(), views[0].clone()];
        let msg = compiled.act(e, &Observation { images: &swapped, ..obs }).unwrap_err().to_string();
        assert!(msg.contains("compiled for 96×64"), "{msg}");
        let again = compiled.act(e, &obs).unwrap();
        assert_eq!(again.normalized, chunk.normalized, "the policy must stay usable, and deterministic, after errors");
        // Seeded noise: reproducible for a seed.
        let drawn = Observation { noise: None, ..obs };
        let a = compiled.act(e, &drawn).unwrap();
        let mut other = policy.compile(e, &opts).unwrap();
        let b = other.act(e, &drawn).unwrap();
        assert_eq!(a.normalized, b.normalized, "the same seed draws the same noise");
        assert!(a.normalized.iter().all(|v| v.is_finite()));
        assert_ne!(a.normalized, again.normalized, "the drawn noise must change the actions");
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

#[test]
fn architecture_must_match_the_weights() {
    each(|e| {
        let dir = package("arch");
        // A package that claims world_tokens but ships only the head.
        std::fs::copy(fixture("policy/head-a/policy.safetensors"), dir.join("policy.safetensors")).unwrap();
        let msg = Policy::load(e, &dir, DType::F32).err().unwrap().to_string();
        assert!(msg.contains("no world_adapter"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

#[test]
fn baseline_reads_the_vlm_features_with_the_prompt_mask() {
    each(|e| {
        let dir = baseline_package("baseline");
        let policy = Policy::load(e, &dir, DType::F32).unwrap();
        let (views, sizes) = tiny_a_views();
        let want_bytes = std::fs::read(fixture("policy/baseline/expected.safetensors")).unwrap();
        let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
        let noise = f32s(&want.tensor("noise").unwrap());
        let obs = Observation {
            images: &views,
            instruction: "put the black bowl on the plate",
            state: None,
            noise: Some(&noise),
            prefix: None,
        };
        // Right-padded by 11 tokens: the head's cross-attention must mask the pads.
        let opts = CompileOptions { max_instruction_tokens: 20, capture: true, ..CompileOptions::new(&sizes) };
        let chunk = policy.compile(e, &opts).unwrap().act(e, &obs).unwrap();
        let what = format!("baseline [{}] actions", config_name(e));
        assert_err_over_rms(&what, &chunk.normalized, &f32s(&want.tensor("actions").unwrap()), F32_BOUND);
        let cap = chunk.capture.unwrap();
        assert!(cap.world_tokens.is_none());
        // The features the head read are the VLM's last pre-norm hidden state.
        let tiny = std::fs::read(fixture("qwen3vl/tiny-a/expected.safetensors")).unwrap();
        let tiny = safetensors::SafeTensors::deserialize(&tiny).unwrap();
        let ids = common::i64s(&tiny.tensor("input_ids").unwrap());
        assert_eq!(cap.input_ids.iter().map(|&i| i as i64).collect::<Vec<_>>(), ids);
        let last = f32s(&tiny.tensor("hidden.3").unwrap());
        assert_eq!(cap.feature_shape, [ids.len(), 80]);
        assert_err_over_rms(
            &format!("baseline [{}] captured features", config_name(e)),
            &cap.features,
            &last,
            F32_BOUND,
        );
        assert_eq!(cap.noise, noise, "the capture holds the noise the flow started from");
        assert_eq!(cap.pixel_shape[1], 1536);
        // A baseline config with adapter weights present is refused.
        std::fs::copy(fixture("policy/adapter-a/policy.safetensors"), dir.join("policy.safetensors")).unwrap();
        let msg = Policy::load(e, &dir, DType::F32).err().unwrap().to_string();
        assert!(msg.contains("qwen_gr00t") && msg.contains("world_adapter"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

#[test]
fn capture_gives_the_world_tokens_and_uncached_conditioning_agrees() {
    each(|e| {
        let dir = package("capture");
        let policy = Policy::load(e, &dir, DType::F32).unwrap();
        let (views, sizes) = tiny_a_views();
        let want_bytes = std::fs::read(fixture("policy/end-to-end/expected.safetensors")).unwrap();
        let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
        let (noise, state) = (f32s(&want.tensor("noise").unwrap()), f32s(&want.tensor("state").unwrap()));
        let obs = Observation {
            images: &views,
            instruction: "put the black bowl on the plate",
            state: Some(&state),
            noise: Some(&noise),
            prefix: None,
        };
        let base = CompileOptions { max_instruction_tokens: 11, with_state: true, ..CompileOptions::new(&sizes) };
        let cached =
            policy.compile(e, &CompileOptions { capture: true, ..base.clone() }).unwrap().act(e, &obs).unwrap();
        let uncached =
            policy.compile(e, &CompileOptions { cache_conditioning: false, ..base }).unwrap().act(e, &obs).unwrap();
        let (w, shape) = cached.capture.unwrap().world_tokens.unwrap();
        assert_eq!(shape, [12, 48]);
        let what = |t: &str| format!("capture [{}] {t}", config_name(e));
        let want_w = f32s(&want.tensor("world_tokens").unwrap());
        assert_err_over_rms(&what("captured world tokens"), &w, &want_w, F32_BOUND);
        assert_eq!(uncached.normalized, cached.normalized, "uncached vs cached conditioning [{}]", config_name(e));
        let want_a = f32s(&want.tensor("actions").unwrap());
        assert_err_over_rms(&what("uncached actions"), &uncached.normalized, &want_a, F32_BOUND);
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

/// The noise drawn when an observation brings none is standard normal: over 16 seeds × 4 control
/// steps (3,584 values) the mean is within 4 standard errors of 0 and the variance within 4 of 1;
/// different seeds draw different noise, and one seed's steps differ from each other.
#[test]
fn drawn_noise_is_standard_normal_and_seeded() {
    let e = common::engine(Setup::Features);
    let dir = package("noise");
    let policy = Policy::load(e, &dir, DType::F32).unwrap();
    let (views, sizes) = tiny_a_views();
    let state = [0.0; 5];
    let obs = Observation {
        images: &views,
        instruction: "put the black bowl on the plate",
        state: Some(&state),
        noise: None,
        prefix: None,
    };
    let mut all = Vec::new();
    let mut firsts: Vec<Vec<f32>> = Vec::new();
    for seed in 0..16 {
        let opts = CompileOptions {
            with_state: true,
            capture: true,
            seed,
            max_instruction_tokens: 11,
            ..CompileOptions::new(&sizes)
        };
        let mut compiled = policy.compile(e, &opts).unwrap();
        let mut steps: Vec<Vec<f32>> = Vec::new();
        for _ in 0..4 {
            let noise = compiled.act(e, &obs).unwrap().capture.unwrap().noise;
            assert_eq!(noise.len(), 8 * 7);
            assert!(!steps.contains(&noise), "seed {seed}: a control step repeated the previous noise");
            steps.push(noise);
        }
        assert!(!firsts.contains(&steps[0]), "seed {seed} draws the noise of an earlier seed");
        firsts.push(steps[0].clone());
        all.extend(steps.concat());
    }
    let n = all.len() as f64;
    let mean = all.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = all.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
    eprintln!("drawn noise over {n} values: mean {mean:.4}, variance {var:.4}");
    assert!(mean.abs() <= 4.0 / n.sqrt(), "mean {mean}");
    assert!((var - 1.0).abs() <= 4.0 * (2.0 / n).sqrt(), "variance {var}");
    std::fs::remove_dir_all(&dir).unwrap();
}
