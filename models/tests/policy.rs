//! The Policy API on a package assembled from the fixtures (tiny-a's Qwen3-VL, adapter-a, head-a):
//! compiled once with room for 16 instruction tokens (so the prompt is right-padded), `act` gives
//! the chained references' actions (the padding changes nothing), un-normalizes with the dataset
//! statistics, refuses bad observations clearly and stays usable after an error, and a control
//! step creates no GPU object.

mod common;

use common::package::{baseline_package, package};
use common::{engine, f32s, fixture, rel_err, tiny_a_views};
use worldtokens_engine::DType;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};

#[test]
fn act_matches_the_references_and_handles_bad_input() {
    let e = engine();
    let dir = package("act");
    let policy = Policy::load(&e, &dir, DType::F32).unwrap();
    let (views, sizes) = tiny_a_views();
    let opts = CompileOptions { max_instruction_tokens: 16, with_state: true, seed: 42, ..CompileOptions::new(&sizes) };
    let mut compiled = policy.compile(&e, &opts).unwrap();
    let want_bytes = std::fs::read(fixture("policy/end-to-end/expected.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
    let (noise, state) = (f32s(&want.tensor("noise").unwrap()), f32s(&want.tensor("state").unwrap()));
    let obs = Observation {
        images: &views,
        instruction: "put the black bowl on the plate",
        state: Some(&state),
        noise: Some(&noise),
    };

    let before = e.counters();
    let chunk = compiled.act(&e, &obs).unwrap();
    assert_eq!(e.counters(), before, "a control step created GPU objects");
    let err = rel_err(&chunk.normalized, &f32s(&want.tensor("actions").unwrap()));
    assert!(err <= 1e-4, "normalized actions: relative error {err:e}");
    eprintln!("act: relative error {err:.2e}, {:.1} ms", chunk.total_ms);
    for (i, (a, n)) in chunk.actions.iter().zip(&chunk.normalized).enumerate() {
        let want = if i % 7 < 3 {
            *n
        } else if i % 7 < 6 {
            2.0 * n
        } else {
            *n
        };
        assert!((a - want).abs() <= 1e-6, "un-normalized action {i}: {a} vs {want}");
    }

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
        let msg = compiled.act(&e, &o).unwrap_err().to_string();
        assert!(msg.contains(says), "{says}: {msg}");
    }
    let swapped = [views[1].clone(), views[0].clone()];
    let msg = compiled.act(&e, &Observation { images: &swapped, ..obs }).unwrap_err().to_string();
    assert!(msg.contains("compiled for 96×64"), "{msg}");
    let again = compiled.act(&e, &obs).unwrap();
    assert_eq!(again.normalized, chunk.normalized, "the policy must stay usable, and deterministic, after errors");
    // Seeded noise: reproducible for a seed.
    let drawn = Observation { noise: None, ..obs };
    let a = compiled.act(&e, &drawn).unwrap();
    let mut other = policy.compile(&e, &opts).unwrap();
    let b = other.act(&e, &drawn).unwrap();
    assert_eq!(a.normalized, b.normalized, "the same seed draws the same noise");
    assert!(a.normalized.iter().all(|v| v.is_finite()));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn architecture_must_match_the_weights() {
    let e = engine();
    let dir = package("arch");
    // A package that claims world_tokens but ships only the head.
    std::fs::copy(fixture("policy/head-a/policy.safetensors"), dir.join("policy.safetensors")).unwrap();
    let msg = Policy::load(&e, &dir, DType::F32).err().unwrap().to_string();
    assert!(msg.contains("no world_adapter"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn baseline_reads_the_vlm_features_with_the_prompt_mask() {
    let e = engine();
    let dir = baseline_package("baseline");
    let policy = Policy::load(&e, &dir, DType::F32).unwrap();
    let (views, sizes) = tiny_a_views();
    let want_bytes = std::fs::read(fixture("policy/baseline/expected.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
    let noise = f32s(&want.tensor("noise").unwrap());
    let obs = Observation {
        images: &views,
        instruction: "put the black bowl on the plate",
        state: None,
        noise: Some(&noise),
    };
    // Right-padded by 11 tokens: the head's cross-attention must mask the pads.
    let opts = CompileOptions { max_instruction_tokens: 20, capture: true, ..CompileOptions::new(&sizes) };
    let chunk = policy.compile(&e, &opts).unwrap().act(&e, &obs).unwrap();
    let err = rel_err(&chunk.normalized, &f32s(&want.tensor("actions").unwrap()));
    eprintln!("baseline: relative error {err:.2e}");
    assert!(err <= 1e-4, "baseline actions: relative error {err:e}");
    let cap = chunk.capture.unwrap();
    assert!(cap.world_tokens.is_none());
    // The features the head read are the VLM's last pre-norm hidden state.
    let tiny = std::fs::read(fixture("qwen3vl/tiny-a/expected.safetensors")).unwrap();
    let tiny = safetensors::SafeTensors::deserialize(&tiny).unwrap();
    let ids = common::i64s(&tiny.tensor("input_ids").unwrap());
    assert_eq!(cap.input_ids.iter().map(|&i| i as i64).collect::<Vec<_>>(), ids);
    let last = f32s(&tiny.tensor("hidden.3").unwrap());
    assert_eq!(cap.feature_shape, [ids.len(), 80]);
    let ferr = rel_err(&cap.features, &last);
    assert!(ferr <= 1e-4, "captured features: relative error {ferr:e}");
    assert_eq!(cap.pixel_shape[1], 1536);
    // A baseline config with adapter weights present is refused.
    std::fs::copy(fixture("policy/adapter-a/policy.safetensors"), dir.join("policy.safetensors")).unwrap();
    let msg = Policy::load(&e, &dir, DType::F32).err().unwrap().to_string();
    assert!(msg.contains("qwen_gr00t") && msg.contains("world_adapter"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn capture_gives_the_world_tokens_and_uncached_conditioning_agrees() {
    let e = engine();
    let dir = package("capture");
    let policy = Policy::load(&e, &dir, DType::F32).unwrap();
    let (views, sizes) = tiny_a_views();
    let want_bytes = std::fs::read(fixture("policy/end-to-end/expected.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
    let (noise, state) = (f32s(&want.tensor("noise").unwrap()), f32s(&want.tensor("state").unwrap()));
    let obs = Observation {
        images: &views,
        instruction: "put the black bowl on the plate",
        state: Some(&state),
        noise: Some(&noise),
    };
    let base = CompileOptions { max_instruction_tokens: 11, with_state: true, ..CompileOptions::new(&sizes) };
    let cached = policy.compile(&e, &CompileOptions { capture: true, ..base.clone() }).unwrap().act(&e, &obs).unwrap();
    let uncached =
        policy.compile(&e, &CompileOptions { cache_conditioning: false, ..base }).unwrap().act(&e, &obs).unwrap();
    let (w, shape) = cached.capture.unwrap().world_tokens.unwrap();
    assert_eq!(shape, [12, 48]);
    let werr = rel_err(&w, &f32s(&want.tensor("world_tokens").unwrap()));
    assert!(werr <= 1e-4, "captured world tokens: relative error {werr:e}");
    let diff = rel_err(&uncached.normalized, &cached.normalized);
    assert!(diff <= 1e-6, "cached vs uncached conditioning: {diff:e}");
    let err = rel_err(&uncached.normalized, &f32s(&want.tensor("actions").unwrap()));
    assert!(err <= 1e-4, "uncached actions: relative error {err:e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
