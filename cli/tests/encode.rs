//! `worldtokens encode` end to end (the real binary): camera-view files and an instruction in, the
//! dumped tensors out, compared with transformers 4.57.0 (tests/fixtures/generate_qwen3vl.py):
//! input ids, position ids and pixel values exactly, hidden states within `F32_BOUND` of the RMS
//! (f32 weights), with the adapter's optional features on and forced off. Bad input exits non-zero
//! with a message and leaves no output file.

use std::path::PathBuf;
use std::process::Command;
use worldtokens_test_support::compare::{assert_err_over_rms, F32_BOUND};
use worldtokens_test_support::engines::{command, Setup};

fn fixture() -> PathBuf {
    worldtokens_test_support::fixture("qwen3vl/tiny-a")
}

fn worldtokens(setup: Setup) -> Command {
    command(env!("CARGO_BIN_EXE_worldtokens"), setup)
}

fn tensors(bytes: &[u8]) -> safetensors::SafeTensors<'_> {
    safetensors::SafeTensors::deserialize(bytes).unwrap()
}

fn f32s(st: &safetensors::SafeTensors, k: &str) -> Vec<f32> {
    st.tensor(k).unwrap().data().chunks(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

fn i64s(st: &safetensors::SafeTensors, k: &str) -> Vec<i64> {
    st.tensor(k).unwrap().data().chunks(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect()
}

#[test]
fn encode_matches_the_reference() {
    for setup in Setup::CLI {
        let dir = fixture();
        let out = std::env::temp_dir().join(format!("wt-encode-{}.safetensors", std::process::id()));
        let o = worldtokens(setup)
            .args(["encode", "--dtype", "f32", "--instruction", "put the black bowl on the plate", "--model"])
            .arg(&dir)
            .arg("--image")
            .arg(dir.join("view0.png"))
            .arg("--image")
            .arg(dir.join("view1.png"))
            .arg("--dump")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}: {}", setup.name(), String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains("39 tokens") && stdout.contains("14 image tokens"), "{stdout}");
        let got_bytes = std::fs::read(&out).unwrap();
        let want_bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
        let (got, want) = (tensors(&got_bytes), tensors(&want_bytes));
        assert_eq!(i64s(&got, "vlm.input_ids"), i64s(&want, "input_ids"));
        assert_eq!(i64s(&got, "vlm.position_ids"), i64s(&want, "position_ids"));
        assert_eq!(f32s(&got, "vision.pixel_values"), f32s(&want, "pixel_values"));
        let layers = want.names().iter().filter(|n| n.starts_with("hidden.")).count() - 1;
        for (g, w) in
            [("vlm.hidden_prenorm", format!("hidden.{layers}")), ("vlm.hidden_normed", "hidden_normed".to_string())]
        {
            let what = format!("encode [{}] {g}", setup.name());
            assert_err_over_rms(&what, &f32s(&got, g), &f32s(&want, &w), F32_BOUND);
        }
        std::fs::remove_file(&out).unwrap();
    }
}

#[test]
fn bad_input_is_explained_and_leaves_nothing() {
    let dir = fixture();
    let out = std::env::temp_dir().join(format!("wt-encode-bad-{}.safetensors", std::process::id()));
    let garbage = std::env::temp_dir().join(format!("wt-garbage-{}.png", std::process::id()));
    std::fs::write(&garbage, b"this is not a png").unwrap();
    let cases: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (vec!["--image".into(), "/no/such/view.png".into()], "cannot read /no/such/view.png"),
        (vec!["--image".into(), garbage.clone().into()], "cannot decode"),
        (vec!["--image".into(), dir.join("view0.png").into(), "--dtype".into(), "f64".into()], "unknown dtype `f64`"),
    ];
    for (extra, says) in cases {
        let o = worldtokens(Setup::Features)
            .args(["encode", "--instruction", "x", "--model"])
            .arg(&dir)
            .args(&extra)
            .arg("--dump")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(says), "{extra:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(!out.exists(), "{extra:?} left an output file");
    }
    let o = worldtokens(Setup::Features)
        .args(["encode", "--instruction", "x", "--model", "/no/such/model", "--image", "a.png"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("/no/such/model does not exist"), "{stderr}");
}
