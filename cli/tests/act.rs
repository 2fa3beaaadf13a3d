//! `worldtokens act` end to end (the real binary) on a tiny policy package assembled from the
//! fixtures: explicit noise gives the references' actions (un-normalized), with the adapter's
//! optional features on and forced off; --json has the documented shape, and bad input exits
//! non-zero with a message.

use std::path::PathBuf;
use std::process::Command;
use worldtokens_test_support::compare::{assert_err_over_rms, F32_BOUND};
use worldtokens_test_support::engines::{command, engine, Setup};
use worldtokens_test_support::package;

fn fixtures() -> PathBuf {
    worldtokens_test_support::fixture("")
}

fn worldtokens(setup: Setup) -> Command {
    command(env!("CARGO_BIN_EXE_worldtokens"), setup)
}

#[test]
fn act_prints_the_reference_actions() {
    let dir = package::package("cli-act");
    let fx = fixtures();
    let want_bytes = std::fs::read(fx.join("policy/end-to-end/expected.safetensors")).unwrap();
    let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
    let f32s = |k: &str| -> Vec<f32> {
        want.tensor(k).unwrap().data().chunks(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
    };
    // The noise file the CLI reads: tensor `noise`, (H, A) f32.
    let noise_file = dir.join("noise.safetensors");
    let noise = f32s("noise");
    let bytes: Vec<u8> = noise.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![8, 7], &bytes).unwrap();
    safetensors::serialize_to_file([("noise", view)], None, &noise_file).unwrap();
    let state: Vec<String> = f32s("state").iter().map(|v| format!("{v}")).collect();
    let vlm = fx.join("qwen3vl/tiny-a");
    for setup in Setup::CLI {
        let o = worldtokens(setup)
            .args([
                "act",
                "--json",
                "--dtype",
                "f32",
                "--instruction",
                "put the black bowl on the plate",
                "--state",
                &state.join(","),
            ])
            .arg("--model")
            .arg(&dir)
            .arg("--image")
            .arg(vlm.join("view0.png"))
            .arg("--image")
            .arg(vlm.join("view1.png"))
            .arg("--noise")
            .arg(&noise_file)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}: {}", setup.name(), String::from_utf8_lossy(&o.stderr));
        let out: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let rows = out["actions"].as_array().unwrap();
        assert_eq!(rows.len(), 8);
        let got: Vec<f32> =
            rows.iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32)).collect();
        // The package's statistics double dims 3..6 (min −2, max 2) and leave the rest.
        let want_actions: Vec<f32> = f32s("actions")
            .iter()
            .enumerate()
            .map(|(i, n)| if (3..6).contains(&(i % 7)) { 2.0 * n } else { *n })
            .collect();
        assert_err_over_rms(&format!("act [{}] actions", setup.name()), &got, &want_actions, F32_BOUND);
        // The parts of the step fit in its total (the GPU regions only where there are timestamps).
        let t = &out["timing_ms"];
        let total = t["total"].as_f64().unwrap();
        assert!(total > 0.0, "{t}");
        let parts: Vec<f64> = ["vision", "text", "adapter", "head"].iter().filter_map(|k| t[k].as_f64()).collect();
        let timed = setup != Setup::Fallback && engine(Setup::Features).caps.timestamps;
        assert_eq!(parts.len(), if timed { 4 } else { 0 }, "{}: {t}", setup.name());
        assert!(parts.iter().all(|&p| p > 0.0) && parts.iter().sum::<f64>() <= total, "{}: {t}", setup.name());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn act_refuses_bad_input() {
    let dir = package::package("cli-act-bad");
    let vlm = fixtures().join("qwen3vl/tiny-a");
    for (extra, says) in [
        (vec!["--state", "1,2,x"], "`x` is not a number"),
        (vec!["--state", "1,2"], "state has 2 values"),
        (vec!["--noise", "/no/such/noise.safetensors"], "cannot read /no/such/noise.safetensors"),
    ] {
        let o = worldtokens(Setup::Features)
            .args(["act", "--instruction", "go"])
            .arg("--model")
            .arg(&dir)
            .arg("--image")
            .arg(vlm.join("view0.png"))
            .arg("--image")
            .arg(vlm.join("view1.png"))
            .args(&extra)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(says) && !stderr.contains("panicked"), "{extra:?}: {stderr}");
    }
    let o = worldtokens(Setup::Features)
        .args(["act", "--instruction", "go", "--image"])
        .arg(vlm.join("view0.png"))
        .arg("--model")
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("2 cameras"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The tensor-core path end to end: `act` on the `small` preset with `WORLDTOKENS_GEMM=coop`
/// matches the default path within the f16 bound (coop rounds the GEMM operands to f16; measured
/// 7.6e-5 of the largest action on lavapipe with the emulation layer), and differs from it (so the
/// cooperative path, not the default, ran: a path the adapter lacks is an error, never a
/// fallback). Needs an adapter with cooperative matrices: `.ci/run` runs it on lavapipe with the
/// emulation layer loaded (`cargo test --test act -- --ignored cooperative`).
#[test]
#[ignore = "needs an adapter with cooperative matrices (on lavapipe: the emulation layer; .ci/run loads it)"]
fn the_cooperative_path_matches_the_default_on_small() {
    let dir = std::env::temp_dir().join(format!("wt-coop-small-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let synth = worldtokens(Setup::Features).args(["synth", "--preset", "small", "--out"]).arg(&dir).output().unwrap();
    assert!(synth.status.success(), "{}", String::from_utf8_lossy(&synth.stderr));
    let assets = fixtures().join("../../models/assets");
    let act = |gemm: Option<&str>| -> Vec<f32> {
        let mut c = worldtokens(Setup::Features);
        if let Some(g) = gemm {
            c.env("WORLDTOKENS_GEMM", g);
        } else {
            // The default path needs no layer (and its shader cache is the usual one).
            c.env_remove("VK_INSTANCE_LAYERS").env_remove("WORLDTOKENS_GEMM");
        }
        let o = c
            .args(["act", "--json", "--seed", "7", "--state=0.1,-0.2,0.3,0,0.5,-0.6,1", "--model"])
            .arg(&dir)
            .arg("--image")
            .arg(assets.join("primary_224x224.png"))
            .arg("--image")
            .arg(assets.join("wrist_300x200.png"))
            .args(["--instruction", "put the bowl on the plate"])
            .output()
            .unwrap();
        assert!(o.status.success(), "act ({gemm:?}): {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().clone())
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let (coop, default) = (act(Some("coop")), act(None));
    let scale = default.iter().fold(0f32, |m, x| m.max(x.abs()));
    let diff = coop.iter().zip(&default).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    eprintln!("cooperative vs default on small: max |diff| {diff:.3e}, max |action| {scale:.3}");
    assert!(diff <= 2e-3 * scale.max(1.0), "the cooperative path is {diff} from the default (scale {scale})");
    assert!(diff > 0.0, "bit-identical actions: the cooperative path did not run");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `act --batch-file`: the observations of one geometry run as one batch, each row's actions the
/// ones `act` gives it alone (within the f32 bound: see models/tests/batch.rs), in order; a bad
/// row gets its own error in its place and fails the exit status, not its neighbours.
#[test]
fn a_batch_file_gives_each_observation_its_own_actions() {
    let dir = package::package("cli-batch");
    let vlm = fixtures().join("qwen3vl/tiny-a");
    let (v0, v1) = (vlm.join("view0.png"), vlm.join("view1.png"));
    let rows = serde_json::json!([
        {"images": [v0, v1], "instruction": "put the black bowl on the plate", "state": [0.1, 0.2, 0.3, 0.4, 0.5], "seed": 1},
        // The views swapped: another geometry (the two views differ in size), so a step of its own.
        {"images": [v1, v0], "instruction": "go", "state": [-0.5, 0.0, 0.5, 1.0, 0.0], "seed": 2},
        {"images": [v0, v1], "instruction": "", "state": [0.0, 0.0, 0.0, 0.0, 0.0], "seed": 3},
        {"images": [v0, v1], "instruction": "go", "state": [1.0], "seed": 4}
    ]);
    let file = dir.join("batch.json");
    std::fs::write(&file, rows.to_string()).unwrap();
    let o = worldtokens(Setup::Features)
        .args(["act", "--json", "--dtype", "f32", "--model"])
        .arg(&dir)
        .arg("--batch-file")
        .arg(&file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("1 of 4 observations failed"), "{stderr}");
    let out: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let out = out.as_array().unwrap();
    assert_eq!(out.len(), 4);
    assert!(out[3]["error"].as_str().unwrap().contains("the state has 1 values"), "{}", out[3]);
    let flat = |v: &serde_json::Value| -> Vec<f32> {
        v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect()
    };
    for (k, row) in rows.as_array().unwrap()[..3].iter().enumerate() {
        let state: Vec<String> = row["state"].as_array().unwrap().iter().map(|v| v.to_string()).collect();
        let images: Vec<&str> = row["images"].as_array().unwrap().iter().map(|p| p.as_str().unwrap()).collect();
        let alone = worldtokens(Setup::Features)
            .args(["act", "--json", "--dtype", "f32", "--model"])
            .arg(&dir)
            .args(["--image", images[0], "--image", images[1], "--instruction", row["instruction"].as_str().unwrap()])
            .args(["--state", &state.join(","), "--seed", &row["seed"].to_string()])
            .output()
            .unwrap();
        assert!(alone.status.success(), "{}", String::from_utf8_lossy(&alone.stderr));
        let alone: serde_json::Value = serde_json::from_slice(&alone.stdout).unwrap();
        assert_err_over_rms(&format!("batch-file row {k}"), &flat(&out[k]), &flat(&alone), F32_BOUND);
    }
    assert!(flat(&out[0]) != flat(&out[1]), "rows 0 and 1 should differ");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Real-time chunking through the CLI: `--prev-actions` (robot units) pulls the executed rows of
/// the chunk to the previous chunk's plan. The same observation and noise run plain and guided
/// towards the plain chunk shifted by 0.5 in every dimension: on the first d rows the guided
/// chunk is far closer to that target than the plain one is (the guidance weight is the largest
/// there); the numbers of the guided flow are the model tests' (models/tests/guidance.rs). Bad
/// prefixes are refused naming their flag.
#[test]
fn prev_actions_guide_the_chunk_and_bad_ones_are_refused() {
    let dir = package::package("cli-act-rtc");
    let vlm = fixtures().join("qwen3vl/tiny-a");
    let act = |extra: &[&str]| {
        worldtokens(Setup::Features)
            .args(["act", "--json", "--dtype", "f32", "--seed", "3", "--state", "0.1,0.2,0.3,0.4,0.5"])
            .args(["--instruction", "put the black bowl on the plate", "--model"])
            .arg(&dir)
            .arg("--image")
            .arg(vlm.join("view0.png"))
            .arg("--image")
            .arg(vlm.join("view1.png"))
            .args(extra)
            .output()
            .unwrap()
    };
    let actions = |o: &std::process::Output| -> Vec<f32> {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        out["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32))
            .collect()
    };
    let plain = actions(&act(&[]));
    let write = |name: &str, values: &[f32], shape: Vec<usize>| {
        let path = dir.join(name);
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, &bytes).unwrap();
        safetensors::serialize_to_file([("actions", view)], None, &path).unwrap();
        path.display().to_string()
    };
    let target: Vec<f32> = plain.iter().map(|a| a + 0.5).collect();
    let prev = write("prev.safetensors", &target, vec![8, 7]);
    let guided = actions(&act(&["--prev-actions", &prev, "--inference-delay", "3", "--prefix-horizon", "6"]));
    let gap = |a: &[f32]| a[..3 * 7].iter().zip(&target).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(
        gap(&guided) < 0.2 * gap(&plain),
        "guided rows 0..3 are {} from the target, plain {}",
        gap(&guided),
        gap(&plain)
    );
    assert_ne!(guided[7 * 7..], plain[7 * 7..], "the unguided rows still follow the guided flow");
    let short = write("short.safetensors", &target[..3 * 7], vec![3, 7]);
    let wide = write("wide.safetensors", &target[..4 * 8], vec![4, 8]);
    for (extra, says) in [
        (vec!["--prev-actions", wide.as_str()], "--prev-actions: the previous actions must be [K, 7]"),
        (
            vec!["--prev-actions", short.as_str(), "--prefix-horizon", "5"],
            "--prefix-horizon: the prefix horizon is 5 but only 3",
        ),
        (vec!["--prev-actions", short.as_str(), "--prefix-schedule", "cosine"], "unknown prefix schedule `cosine`"),
        (
            vec!["--prev-actions", short.as_str(), "--max-guidance", "-1"],
            "--max-guidance: the maximum guidance weight is -1",
        ),
        (vec!["--inference-delay", "2"], "--prev-actions"),
    ] {
        let o = act(&extra);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(says) && !stderr.contains("panicked"), "{extra:?}: {stderr}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
