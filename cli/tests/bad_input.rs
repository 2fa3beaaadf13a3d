//! Issue 13 through the real binary: flags and files that used to abort, hang, clobber a user's
//! file or give a plausible wrong action now exit non-zero with a message that says what to do
//! (or, where a default is meant, run and say so).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use worldtokens_test_support::engines::{command, Setup};
use worldtokens_test_support::{fixture, package};

fn worldtokens(cache: &Path) -> Command {
    let mut c = command(env!("CARGO_BIN_EXE_worldtokens"), Setup::Features);
    c.env("WORLDTOKENS_CACHE", cache);
    c
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wt-cli-bad-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ok(o: Output, what: &str) -> (String, String) {
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(o.status.success(), "{what} failed:\n{out}\n{err}");
    (out, err)
}

/// A failure with a message and no panic (or abort).
fn fails(o: Output, says: &str) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "expected a failure mentioning `{says}`; stderr: {err}");
    assert!(o.status.code().is_some(), "killed by a signal (an abort?): {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert!(err.contains(says), "expected `{says}` in: {err}");
    err
}

/// The state the test package's 5-D state encoder takes.
const STATE: [&str; 2] = ["--state", "0.1,0.2,0.3,0.4,0.5"];

/// A scratch folder and a fresh copy of the test package (tiny-a, adapter-a, head-a).
fn scene(tag: &str) -> (PathBuf, PathBuf) {
    (tmp(tag), package::package(&format!("cli-bad-{tag}")))
}

fn clean(scene: (PathBuf, PathBuf)) {
    std::fs::remove_dir_all(&scene.0).unwrap();
    std::fs::remove_dir_all(&scene.1).unwrap();
}

fn views() -> [PathBuf; 2] {
    let v = fixture("qwen3vl/tiny-a");
    [v.join("view0.png"), v.join("view1.png")]
}

/// `act` on `model` with the tiny-a views, in f32, and these extra flags.
fn act(d: &Path, model: &Path, extra: &[&str]) -> Output {
    let [v0, v1] = views();
    worldtokens(&d.join("cache"))
        .current_dir(d)
        .args(["act", "--json", "--dtype", "f32", "--instruction", "go", "--model"])
        .arg(model)
        .arg("--image")
        .arg(v0)
        .arg("--image")
        .arg(v1)
        .args(extra)
        .output()
        .unwrap()
}

fn noise_file(path: &Path, shape: &[usize]) {
    let n: usize = shape.iter().product();
    let bytes: Vec<u8> = (0..n).flat_map(|i| ((i as f32 * 0.37).sin()).to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.to_vec(), &bytes).unwrap();
    safetensors::serialize_to_file([("noise", view)], None, path).unwrap();
}

/// Class 2: sizes on the command line are checked against the limits before anything is made.
#[test]
fn absurd_flags_are_refused_before_anything_is_allocated() {
    let d = tmp("flags");
    let w = |args: &[&str]| worldtokens(&d.join("cache")).args(args).output().unwrap();
    // Used to abort allocating 30 GB for the resized sample views.
    fails(w(&["bench", "--image-size", "100000x100000"]), "16384 pixels a side");
    fails(w(&["bench", "--image-size", "16384x16384"]), "4096×4096");
    fails(w(&["bench", "--views", "1000000"]), "outside 1..=64");
    fails(w(&["bench", "--iters", "0"]), "outside 1..=1000000");
    fails(w(&["bench", "--steps", "1000000000"]), "outside 1..=1000");
    fails(w(&["bench", "--batch", "0"]), "outside 1..=256");
    // Used to wrap around (or overflow) sizing the prompt.
    fails(w(&["act", "--max-instruction-tokens", "18446744073709551615"]), "outside 0..=8192");
    // `serve` refuses it at start, as `act` does (it used to start, then fail every request).
    fails(w(&["serve", "--port", "0", "--max-instruction-tokens", "9000"]), "outside 0..=8192");
    assert!(!d.join("cache").exists(), "nothing was synthesized for refused flags");
    std::fs::remove_dir_all(&d).unwrap();
}

/// Class 3: an image path that never ends is refused.
#[test]
fn endless_image_paths_are_refused() {
    let (d, pkg) = scene("images");
    let [v0, _] = views();
    let o = worldtokens(&d)
        .args(["act", "--model"])
        .arg(&pkg)
        .args(["--image", "/dev/zero", "--image"])
        .arg(&v0)
        .output()
        .unwrap();
    fails(o, "not a regular file");
    clean((d, pkg));
}

/// Class 5: the noise must have the chunk's shape; a needed state cannot be left out silently.
#[test]
fn noise_shape_and_state_are_checked() {
    let (d, pkg) = scene("noise");
    // [H, A] and [1, H, A] give the same actions; [A, H] (the same 56 values) is refused.
    noise_file(&d.join("ha.safetensors"), &[8, 7]);
    noise_file(&d.join("1ha.safetensors"), &[1, 8, 7]);
    noise_file(&d.join("ah.safetensors"), &[7, 8]);
    let with = |f: &'static str| [&STATE[..], &["--noise", f]].concat();
    let (a, _) = ok(act(&d, &pkg, &with("ha.safetensors")), "act [H, A] noise");
    let (b, _) = ok(act(&d, &pkg, &with("1ha.safetensors")), "act [1, H, A] noise");
    let actions = |out: &str| serde_json::from_str::<serde_json::Value>(out.trim()).unwrap()["actions"].clone();
    assert_eq!(actions(&a), actions(&b));
    let e = fails(act(&d, &pkg, &with("ah.safetensors")), "has shape [7, 8]");
    assert!(e.contains("[8, 7]") && e.contains("transposed"), "{e}");
    // The package's head has a 5-D state encoder: no --state is an error, unless --no-state.
    fails(act(&d, &pkg, &[]), "--no-state");
    ok(act(&d, &pkg, &["--no-state"]), "act --no-state");
    clean((d, pkg));
}

/// Class 5: a statistics file the config names must exist; a package without any says so.
#[test]
fn missing_statistics_are_an_error_when_named_and_a_note_otherwise() {
    let (d, pkg) = scene("stats");
    std::fs::remove_file(pkg.join("dataset_statistics.json")).unwrap();
    let (_, err) = ok(act(&d, &pkg, &STATE), "act without statistics");
    assert!(err.contains("note:") && err.contains("returned normalized"), "{err}");
    let cfg = std::fs::read_to_string(pkg.join("policy_config.json")).unwrap();
    let named = cfg.replacen('{', r#"{"action_normalization": {"stats": "norm_stats.json"}, "#, 1);
    std::fs::write(pkg.join("policy_config.json"), named).unwrap();
    fails(act(&d, &pkg, &STATE), "names the statistics file `norm_stats.json`");
    clean((d, pkg));
}

/// Class 5: inspect checks sizes against the limits and the weights against the configs.
#[test]
fn inspect_refuses_impossible_configs() {
    let (d, pkg) = scene("inspect");
    let w = |p: &Path| worldtokens(&d).arg("inspect").arg(p).output().unwrap();
    ok(w(&pkg), "inspect a good package");
    let cfg = std::fs::read_to_string(pkg.join("policy_config.json")).unwrap();
    // 10⁹ blocks: refused by the limit, without building a manifest of 10⁹ entries.
    std::fs::write(pkg.join("policy_config.json"), cfg.replace("\"num_layers\": 4", "\"num_layers\": 1000000000"))
        .unwrap();
    fails(w(&pkg), "action_head.num_layers is 1000000000, over this engine's limit");
    // A config the weights do not match (3 DiT blocks declared, 4 present; a wider adapter).
    std::fs::write(pkg.join("policy_config.json"), cfg.replace("\"num_layers\": 4", "\"num_layers\": 3")).unwrap();
    ok(w(&pkg), "fewer blocks than the file holds (the rest is unused)");
    std::fs::write(pkg.join("policy_config.json"), cfg.replace("\"num_layers\": 4", "\"num_layers\": 5")).unwrap();
    fails(w(&pkg), "missing tensor `action_model.model.transformer_blocks.4.");
    std::fs::write(pkg.join("policy_config.json"), cfg.replace("\"ffn_size\": 56", "\"ffn_size\": 64")).unwrap();
    fails(w(&pkg), "but the configs call for");
    clean((d, pkg));
}

/// Class 6: --dump X and convert --out X never touch the user's X.partial, nor X itself.
#[test]
fn outputs_never_clobber_the_users_files() {
    let (d, pkg) = scene("clobber");
    for name in ["dump.safetensors.partial", "out.wt.safetensors.partial", "dump.partial"] {
        std::fs::write(d.join(name), format!("the user's {name}")).unwrap();
    }
    ok(act(&d, &pkg, &[&STATE[..], &["--dump", "dump.safetensors"]].concat()), "act --dump");
    ok(act(&d, &pkg, &[&STATE[..], &["--dump", "dump"]].concat()), "act --dump without an extension");
    let o = worldtokens(&d).current_dir(&d).arg("convert").arg(&pkg).args(["--out", "out.wt.safetensors"]).output();
    ok(o.unwrap(), "convert");
    for name in ["dump.safetensors.partial", "out.wt.safetensors.partial", "dump.partial"] {
        assert_eq!(std::fs::read_to_string(d.join(name)).unwrap(), format!("the user's {name}"), "{name} was touched");
    }
    assert!(safetensors::SafeTensors::deserialize(&std::fs::read(d.join("dump.safetensors")).unwrap()).is_ok());
    assert!(safetensors::SafeTensors::deserialize(&std::fs::read(d.join("dump")).unwrap()).is_ok());
    fails(act(&d, &pkg, &[&STATE[..], &["--dump", "dump.safetensors"]].concat()), "already exists");
    // No temporary file is left behind.
    let left: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("wt-partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    clean((d, pkg));
}
