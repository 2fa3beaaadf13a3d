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
