//! The shell workflow through the real binary on the `tiny` preset: synth → inspect → convert →
//! inspect → act (source and converted give identical actions for the same noise; --dump) →
//! bench --json; a starVLA framework checkpoint written by torch.save (.pt) converts to exactly the
//! tensors of its source-package twin; a quantized policy (`convert --quantize`) through inspect,
//! act (as the same quantization applied while loading), bench and serve; bad input exits non-zero
//! with a message, never panics and leaves no partial output behind.

mod common;

use common::{call, connect, f32s, get, observation, Server};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use worldtokens_test_support::engines::{command, Setup};
use worldtokens_test_support::package;

fn fixtures() -> PathBuf {
    worldtokens_test_support::fixture("")
}

fn worldtokens(cache: &Path) -> Command {
    in_setup(cache, Setup::Features)
}

fn in_setup(cache: &Path, setup: Setup) -> Command {
    let mut c = command(env!("CARGO_BIN_EXE_worldtokens"), setup);
    c.env("WORLDTOKENS_CACHE", cache);
    c
}

fn ok(o: Output, what: &str) -> String {
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{what} failed:\n{out}\n{err}");
    out.into_owned()
}

/// A failure with a message and no panic.
fn fails(o: Output, says: &str) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "expected a failure mentioning `{says}`");
    assert!(!err.contains("panicked"), "panicked: {err}");
    assert!(err.to_lowercase().contains(&says.to_lowercase()), "expected `{says}` in: {err}");
    err
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wt-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {s}"))
}

fn actions(v: &serde_json::Value) -> Vec<f64> {
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect()
}

/// What `bench --json` reports must hang together: the quantiles are those of its samples, the
/// cold start's total is its parts' sum, the GPU split (medians of the timed regions) fits in the
/// median step, and the rates follow from the median.
fn check_bench(bench: &serde_json::Value, setup: Setup) {
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v} in {bench}"));
    let steps = &bench["step_ms"];
    let mut samples: Vec<f64> = steps["samples"].as_array().unwrap().iter().map(f).collect();
    assert_eq!(samples.len(), 2, "{bench}");
    assert!(samples.iter().all(|&s| s > 0.0), "{bench}");
    samples.sort_by(f64::total_cmp);
    // Two samples: the quantiles interpolate between them, and the median is their mean, so the
    // GPU split (the sum of the regions' means) fits in it exactly as each step's regions fit in
    // that step.
    let (lo, hi) = (samples[0], samples[1]);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs();
    assert!(close(f(&steps["median"]), (lo + hi) / 2.0), "{bench}");
    assert_eq!(f(&steps["max"]), hi, "{bench}");
    assert!(close(f(&steps["p10"]), lo + 0.1 * (hi - lo)) && close(f(&steps["p90"]), lo + 0.9 * (hi - lo)), "{bench}");
    let median = f(&steps["median"]);
    let cold = &bench["cold_start_ms"];
    let parts: f64 = ["device", "load", "compile", "first_step"].iter().map(|k| f(&cold[k])).sum();
    assert!(close(f(&cold["total"]), parts), "{bench}");
    assert!(f(&cold["read_weights"]) > 0.0, "{bench}");
    match (&bench["gpu_split_ms"], setup) {
        (serde_json::Value::String(why), Setup::Fallback) => assert!(why.contains("unavailable"), "{bench}"),
        (serde_json::Value::Object(split), Setup::Features) => {
            let keys: Vec<&str> = split.keys().map(String::as_str).collect();
            assert_eq!(keys, ["adapter", "head", "vlm"], "{bench}"); // serde_json's map is sorted
            let sum: f64 = split.values().map(f).sum();
            assert!(
                split.values().all(|v| f(v) > 0.0) && sum <= median,
                "GPU split {sum} ms > median step {median} ms"
            );
        }
        (split, _) => panic!("{}: unexpected GPU split {split}", setup.name()),
    }
    let horizon = bench["action_horizon"].as_u64().unwrap() as f64;
    let batch = bench["batch"].as_u64().unwrap() as f64;
    assert!(close(f(&bench["actions_per_second"]), batch * horizon * 1e3 / median), "{bench}");
    assert!(close(f(&bench["chunks_per_second"]), batch * 1e3 / median), "{bench}");
    assert_eq!(bench["steps"], 4);
    assert_eq!(bench["views"], 2);
    assert_eq!(bench["image_size"], serde_json::json!([224, 224]));
    assert_eq!(bench["random_weights"], true);
    assert!(bench["adapter"].as_str().is_some() && bench["dtype"] == "f32");
}

#[test]
fn synth_convert_inspect_act_bench() {
    let d = tmp("workflow");
    let w = |args: &[&str]| worldtokens(&d).current_dir(&d).args(args).output().unwrap();
    let fx = fixtures().join("preprocess");
    let (v0, v1) = (fx.join("astronaut_224.png"), fx.join("coffee_200x300.png"));
    let (v0, v1) = (v0.to_str().unwrap(), v1.to_str().unwrap());

    let out = ok(w(&["synth", "--preset", "tiny", "--out", "tiny", "--seed", "3"]), "synth");
    assert!(out.contains("random weights"), "{out}");
    for f in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "policy_config.json",
        "policy.safetensors",
        "dataset_statistics.json",
    ] {
        assert!(d.join("tiny").join(f).is_file(), "synth wrote no {f}");
    }
    let src = json(&ok(w(&["inspect", "tiny", "--json"]), "inspect"));
    assert_eq!(src["architecture"], "world_tokens");
    assert_eq!(src["random_weights"], true);
    assert_eq!(src["dit_variant"], "interleaved cross/self-attention");
    assert_eq!(src["cameras"], serde_json::json!(["primary", "wrist"]));

    let out = ok(w(&["convert", "tiny", "--out", "tiny.wt.safetensors", "--dtype", "f32"]), "convert");
    assert!(out.contains("kept") && out.contains("dropped nothing"), "{out}");
    let conv = json(&ok(w(&["inspect", "tiny.wt.safetensors", "--json", "--tensors"]), "inspect converted"));
    assert_eq!(conv["parameters"], src["parameters"], "conversion changed the parameter count");
    assert_eq!(conv["runtime_dtype"], "f32");
    assert!(conv["tensors"].as_array().unwrap().iter().any(|t| t["name"] == "action_model.future_tokens.weight"));

    // The same noise (the seed) through the source package and the converted file, in f32.
    let act = |model: &str, extra: &[&str]| {
        let mut args =
            vec!["act", "--json", "--model", model, "--image", v0, "--image", v1, "--seed", "5", "--dtype", "f32"];
        args.extend_from_slice(extra);
        json(&ok(w(&args), "act"))
    };
    let a = act("tiny", &["--state", "0.1,-0.2,0.3,0,0,0,1"]);
    let b = act("tiny.wt.safetensors", &["--state", "0.1,-0.2,0.3,0,0,0,1", "--dump", "dump.safetensors"]);
    assert_eq!(actions(&a).len(), 56);
    assert_eq!(actions(&a), actions(&b), "source and converted packages give different actions");
    let bytes = std::fs::read(d.join("dump.safetensors")).unwrap();
    let dump = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> = dump.names().into_iter().map(str::to_string).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "actions",
            "actions.normalized",
            "adapter.world_tokens",
            "vision.pixel_values",
            "vlm.features",
            "vlm.input_ids"
        ]
    );
    assert_eq!(dump.tensor("adapter.world_tokens").unwrap().shape(), [16, 64]);
    assert_eq!(
        dump.tensor("vision.pixel_values").unwrap().shape(),
        [2 * 256, 1536],
        "224² views become 256² (min_pixels)"
    );
    let dumped: Vec<f64> = dump
        .tensor("actions")
        .unwrap()
        .data()
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
        .collect();
    let printed: Vec<f32> = actions(&b).iter().map(|&v| v as f32).collect();
    assert_eq!(dumped.iter().map(|&v| v as f32).collect::<Vec<_>>(), printed, "--dump and --json disagree");

    // bench --json: the figures are consistent with each other and with its samples, in both
    // configurations (the fallback has no timestamps, so no GPU split).
    for setup in Setup::CLI {
        let args = ["bench", "--model", "tiny.wt.safetensors", "--json", "--iters", "2", "--warmup", "0"];
        let bench = json(&ok(in_setup(&d, setup).current_dir(&d).args(args).output().unwrap(), "bench"));
        assert_eq!(bench["batch"], 1, "the protocol's batch");
        check_bench(&bench, setup);
    }
    // bench --batch 3: one step for three chunks, throughput counting all of them.
    let args = ["bench", "--model", "tiny.wt.safetensors", "--json", "--iters", "2", "--warmup", "0", "--batch", "3"];
    let bench = json(&ok(in_setup(&d, Setup::Features).current_dir(&d).args(args).output().unwrap(), "bench --batch"));
    assert_eq!(bench["batch"], 3, "{bench}");
    check_bench(&bench, Setup::Features);

    // Bad input: refused, and nothing half-written is left.
    fails(w(&["synth", "--preset", "huge", "--out", "x"]), "unknown preset `huge`");
    ok(w(&["synth", "--preset", "tiny", "--out", "slash/"]), "synth with a trailing slash");
    assert!(d.join("slash/policy.safetensors").is_file());
    fails(w(&["synth", "--preset", "tiny", "--out", "tiny"]), "already exists");
    fails(w(&["convert", "tiny", "--out", "t16.wt.safetensors", "--dtype", "f8"]), "unknown dtype `f8`");
    let full = std::fs::read(d.join("tiny.wt.safetensors")).unwrap();
    std::fs::write(d.join("cut.wt.safetensors"), &full[..full.len() / 2]).unwrap();
    fails(w(&["inspect", "cut.wt.safetensors"]), "not a valid safetensors file");
    fails(w(&["act", "--model", "cut.wt.safetensors", "--image", v0, "--image", v1]), "not a valid safetensors file");
    fails(w(&["convert", "cut.wt.safetensors", "--out", "again.wt.safetensors"]), "not a valid safetensors file");
    std::fs::remove_file(d.join("tiny/tokenizer.json")).unwrap();
    fails(w(&["convert", "tiny", "--out", "notok.wt.safetensors"]), "tokenizer.json is missing");
    fails(w(&["act", "--model", "tiny", "--image", v0, "--image", v1]), "tokenizer.json is missing");
    fails(w(&["act", "--model", "tiny.wt.safetensors", "--image", v0]), "2 cameras");
    let left: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| {
            n.contains("partial")
                || n.starts_with("t16")
                || n.starts_with("again")
                || n.starts_with("notok")
                || n == "x"
        })
        .collect();
    assert!(left.is_empty(), "partial output left behind: {left:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// The README's first command: `act` with no arguments runs the built-in `small` policy on the
/// bundled views, synthesized once into the cache, and says its weights are random.
#[test]
fn act_runs_the_built_in_policy() {
    let d = tmp("builtin");
    let out = ok(worldtokens(&d.join("cache")).arg("act").output().unwrap(), "act");
    assert!(out.contains("built-in `small` preset (RANDOM weights") && out.contains("bundled sample views"), "{out}");
    // 8 rows of 7 finite actions.
    let rows: Vec<Vec<f64>> = out
        .lines()
        .filter(|l| l.starts_with("  "))
        .map(|l| l.split_whitespace().map(|v| v.parse::<f64>().unwrap_or_else(|_| panic!("`{v}` in {l}"))).collect())
        .collect();
    assert_eq!(rows.len(), 8, "8 action rows: {out}");
    assert!(rows.iter().all(|r| r.len() == 7 && r.iter().all(|v| v.is_finite())), "8 × 7 finite actions: {out}");
    assert!(d.join("cache/preset-small-seed0-bf16-v1/policy.safetensors").is_file());
    // Second use, as JSON: no synthesis, the same actions (seed 0) as the text printed to 4 places.
    let again = json(&ok(worldtokens(&d.join("cache")).args(["act", "--json"]).output().unwrap(), "act again"));
    let printed: Vec<f64> = rows.concat();
    let exact = actions(&again);
    assert_eq!(exact.len(), printed.len());
    for (i, (a, p)) in exact.iter().zip(&printed).enumerate() {
        assert!((a - p).abs() <= 5e-5 + 1e-12 * a.abs(), "action {i}: JSON {a}, text {p}");
    }
    // Another seed draws other noise, hence other actions.
    let other =
        json(&ok(worldtokens(&d.join("cache")).args(["act", "--json", "--seed", "1"]).output().unwrap(), "act"));
    assert_ne!(actions(&other), exact, "--seed 1 gave the actions of seed 0");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn framework_checkpoint_converts_like_its_source_package() {
    let d = tmp("framework");
    let w = |args: &[&str]| worldtokens(&d).current_dir(&d).args(args).output().unwrap();
    // The source package twin: the same fixture tensors in the source package layout (docs/REFERENCE.md §12.1).
    let pkg = package::package("cli-framework");
    let out = ok(
        w(&["convert", pkg.to_str().unwrap(), "--out", "from-source.wt.safetensors", "--dtype", "f32"]),
        "convert source",
    );
    assert!(out.contains("dropped nothing"), "{out}");
    // The .pt written by torch.save in reference_policy.py; its configs are the package's.
    let pt = fixtures().join("policy/framework/steps_10_pytorch_model.pt");
    let args = [
        "convert",
        pt.to_str().unwrap(),
        "--configs",
        pkg.to_str().unwrap(),
        "--out",
        "from-pt.wt.safetensors",
        "--dtype",
        "f32",
    ];
    let out = ok(w(&args), "convert .pt");
    assert!(out.contains("lm_head") && out.contains("world_model.decoder.weight"), "the drop report: {out}");
    let read = |f: &str| std::fs::read(d.join(f)).unwrap();
    let (a, b) = (read("from-source.wt.safetensors"), read("from-pt.wt.safetensors"));
    let (a, b) =
        (safetensors::SafeTensors::deserialize(&a).unwrap(), safetensors::SafeTensors::deserialize(&b).unwrap());
    let mut names: Vec<String> = a.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut other: Vec<String> = b.names().into_iter().map(str::to_string).collect();
    other.sort();
    assert_eq!(names, other);
    for n in &names {
        let (x, y) = (a.tensor(n).unwrap(), b.tensor(n).unwrap());
        assert_eq!((x.dtype(), x.shape()), (y.dtype(), y.shape()), "{n}");
        assert!(x.data() == y.data(), "tensor {n} differs between the .pt and the source package");
    }
    // inspect shows what a framework checkpoint holds, by prefix.
    let out = ok(w(&["inspect", pt.to_str().unwrap()]), "inspect .pt");
    assert!(
        out.contains("not a policy package") && out.contains("world_model") && out.contains("action_model"),
        "{out}"
    );
    // A pickle that asks to run code is refused before anything is written.
    let evil = fixtures().join("pt/evil.pt");
    let args = ["convert", evil.to_str().unwrap(), "--configs", pkg.to_str().unwrap(), "--out", "evil.wt.safetensors"];
    fails(w(&args), "refusing");
    assert!(!d.join("evil.wt.safetensors").exists());
    // A truncated .pt.
    let bytes = std::fs::read(&pt).unwrap();
    std::fs::write(d.join("cut.pt"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    let args = ["convert", "cut.pt", "--configs", pkg.to_str().unwrap(), "--out", "cut.wt.safetensors"];
    fails(w(&args), "cut.pt");
    assert!(!d.join("cut.wt.safetensors").exists());
    std::fs::remove_dir_all(&d).unwrap();
    std::fs::remove_dir_all(&pkg).unwrap();
}

/// `tune` measures every shape of the policy (on an adapter with timestamps), writes the choices
/// into the cache folder's kernels/, and a later `bench` reads them instead of measuring; every
/// choice is a candidate that ran. Without timestamps, the fixed table, and nothing written.
#[test]
fn tune_caches_the_choices_that_bench_then_reads() {
    let d = tmp("tune");
    let quick = ["--preset", "tiny", "--iters", "1", "--warmup", "0", "--json"];
    let tune = ok(worldtokens(&d).arg("tune").args(quick).output().unwrap(), "tune");
    let k = json(&tune)["kernel_choices"].clone();
    assert_eq!(k["mode"], "on", "{k}");
    let shapes = k["shapes"].as_array().unwrap();
    assert!(shapes.iter().any(|s| s["op"] == "gemm") && shapes.iter().any(|s| s["op"] == "attention"), "{k}");
    assert_eq!(k["measured"].as_u64().unwrap() as usize, shapes.len(), "{k}");
    for s in shapes {
        let chosen = s["kernel"].as_str().unwrap();
        assert!(s["candidates_us"][chosen].as_f64().is_some_and(|us| us > 0.0), "{s}");
        assert_eq!(s["cached"], false);
    }
    // Counted where the adapter has f16 (lavapipe does): none of the preset's weights is beyond
    // f16's range.
    let w = &k["weights_f16"];
    assert!(w["values"].as_u64().is_some() && w["beyond"] == 0, "{w}");
    let file = PathBuf::from(k["file"].as_str().unwrap());
    assert!(file.starts_with(d.join("kernels")) && file.is_file(), "{file:?}");
    let bench = ok(worldtokens(&d).arg("bench").args(quick).output().unwrap(), "bench");
    let b = json(&bench)["kernel_choices"].clone();
    assert_eq!((b["mode"].as_str(), b["measured"].as_u64()), (Some("auto"), Some(0)), "{b}");
    assert_eq!(b["shapes"].as_array().unwrap().len(), shapes.len(), "{b}");
    assert!(b["shapes"].as_array().unwrap().iter().all(|s| s["cached"] == true), "{b}");
    // No timestamps (optional features off): nothing measured, the fixed table.
    let plain = ok(in_setup(&d, Setup::Fallback).arg("tune").args(quick).output().unwrap(), "tune (fallback)");
    let p = json(&plain)["kernel_choices"].clone();
    assert_eq!((p["measured"].as_u64(), p["shapes"].as_array().map(Vec::len)), (Some(0), Some(0)), "{p}");
    fails(worldtokens(&d).args(["--tune", "sometimes", "devices"]).output().unwrap(), "unknown tuning mode");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn convert_inspect_act_bench_serve_a_quantized_policy() {
    let d = tmp("quantized");
    let w = |args: &[&str]| worldtokens(&d).current_dir(&d).args(args).output().unwrap();
    ok(w(&["synth", "--preset", "tiny", "--out", "tiny", "--seed", "2"]), "synth");
    let out =
        ok(w(&["convert", "tiny", "--out", "q.wt.safetensors", "--quantize", "int4", "--group", "32"]), "convert");
    assert!(out.contains("quantized") && out.contains("int4-g32"), "{out}");
    assert!(out.contains("patch_embed"), "the kept patch embedding is not listed: {out}");
    ok(w(&["convert", "tiny", "--out", "b.wt.safetensors"]), "convert bf16");

    let info = |f: &str| json(&ok(w(&["inspect", f, "--json"]), "inspect"));
    let (q, b) = (info("q.wt.safetensors"), info("b.wt.safetensors"));
    assert_eq!(q["quantization"], "int4-g32");
    assert_eq!(q["parameters"], b["parameters"], "quantization changed the parameter count");
    let gpu = |v: &serde_json::Value| {
        v["parts"].as_object().unwrap().values().map(|p| p["gpu_bytes"].as_u64().unwrap()).sum::<u64>()
    };
    assert!(gpu(&q) < gpu(&b), "int4 takes {} GPU bytes, bf16 {}", gpu(&q), gpu(&b));
    let lm = q["parts"]["language_model"]["matrices"].as_str().unwrap();
    assert!(lm.starts_with("int4-g32 ×"), "{lm}");

    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/assets");
    let (v0, v1) = (assets.join("primary_224x224.png"), assets.join("wrist_300x200.png"));
    let act = |model: &str, extra: &[&str]| {
        let mut args = vec!["act", "--json", "--model", model, "--seed", "4", "--state", "0.1,0,0,0,0,0,1"];
        args.extend(["--image", v0.to_str().unwrap(), "--image", v1.to_str().unwrap()]);
        args.extend_from_slice(extra);
        actions(&json(&ok(w(&args), "act")))
    };
    let converted = act("q.wt.safetensors", &[]);
    assert_eq!(converted, act("tiny", &["--dtype", "int4-g32"]), "converted and load-time int4 differ");
    assert_ne!(converted, act("tiny", &[]), "int4 acted exactly as bf16");

    let bench =
        json(&ok(w(&["bench", "--model", "q.wt.safetensors", "--json", "--iters", "1", "--warmup", "0"]), "bench"));
    assert!(bench["step_ms"]["median"].as_f64().unwrap() > 0.0, "{bench}");
    assert_eq!((bench["quantization"].as_str(), bench["dtype"].as_str()), (Some("int4-g32"), Some("bf16")), "{bench}");

    // serve: a websocket client gets a finite chunk from the quantized file.
    let mut cmd = worldtokens(&d);
    cmd.args(["serve", "--port", "0", "--model"]).arg(d.join("q.wt.safetensors"));
    let server = Server::start(cmd);
    let mut ws = connect(server.port);
    let reply = call(&mut ws, &observation());
    let (got, shape) = f32s(get(&reply, "actions").unwrap());
    assert_eq!(shape, [8, 7]);
    assert!(got.iter().all(|v| v.is_finite()));
    drop(server);

    // Misuse, each refused with what to do.
    fails(w(&["convert", "tiny", "--out", "x.wt.safetensors", "--quantize", "int4", "--group", "48"]), "32, 64 or 128");
    fails(w(&["convert", "tiny", "--out", "x.wt.safetensors", "--keep", "action_model.*"]), "add --quantize");
    fails(w(&["convert", "tiny", "--out", "x.wt.safetensors", "--quantize", "int3"]), "use int8 or int4");
    fails(w(&["convert", "q.wt.safetensors", "--out", "x.wt.safetensors"]), "already quantized");
    // One block's K of the adapter's stacked cross-attention K/V: the buffer decides, so say which.
    let keep_k = [
        "convert",
        "tiny",
        "--out",
        "x.wt.safetensors",
        "--quantize",
        "int8",
        "--keep",
        "*.blocks.0.cross_attn.k_proj.*",
    ];
    fails(w(&keep_k), "fused buffer `world_adapter.blocks.cross_attn.kv.weight`");
    // A pattern naming one of q | k | v keeps the block's fused projection.
    let keep_q = [
        "convert",
        "tiny",
        "--out",
        "k.wt.safetensors",
        "--quantize",
        "int8",
        "--keep",
        "model.language_model.layers.0.self_attn.q_proj.weight",
    ];
    let out = ok(w(&keep_q), "convert --keep one part");
    assert!(out.contains("self_attn.k_proj.weight"), "the fused k_proj was not kept with q_proj: {out}");
    let mut args = vec!["act", "--model", "q.wt.safetensors", "--dtype", "int8", "--state", "0,0,0,0,0,0,1"];
    args.extend(["--image", v0.to_str().unwrap(), "--image", v1.to_str().unwrap()]);
    fails(w(&args), "quantized as int4-g32");
    assert!(!d.join("x.wt.safetensors").exists());
    assert!(d.join("k.wt.safetensors").exists());
    std::fs::remove_dir_all(&d).unwrap();
}
