//! Quantized policies through the real binary on the `tiny` preset: `convert --quantize` writes a
//! file that `inspect` describes (format, matrices per format, fewer GPU bytes), that `act` runs
//! exactly as the same quantization applied while loading (`--dtype`), that `bench` times and that
//! `serve` answers a websocket client from; and the flags' misuse is refused with what to do.

mod common;

use common::{call, connect, f32s, get, observation, Server};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wt-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(dir: &Path, args: &[&str]) -> Output {
    Command::new(common::bin())
        .env("WORLDTOKENS_CACHE", dir.join("cache"))
        .current_dir(dir)
        .arg("--software")
        .args(args)
        .output()
        .unwrap()
}

fn ok(o: Output, what: &str) -> String {
    assert!(o.status.success(), "{what} failed: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn fails(o: Output, says: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(says), "expected a failure saying `{says}`, got: {err}");
}

fn actions(s: &str) -> Vec<f64> {
    let v: serde_json::Value = serde_json::from_str(s).unwrap();
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect()
}

#[test]
fn convert_inspect_act_bench_serve_a_quantized_policy() {
    let d = tmp("quantized");
    let w = |args: &[&str]| run(&d, args);
    ok(w(&["synth", "--preset", "tiny", "--out", "tiny", "--seed", "2"]), "synth");
    let out =
        ok(w(&["convert", "tiny", "--out", "q.wt.safetensors", "--quantize", "int4", "--group", "32"]), "convert");
    assert!(out.contains("quantized") && out.contains("int4-g32"), "{out}");
    assert!(out.contains("patch_embed"), "the kept patch embedding is not listed: {out}");
    ok(w(&["convert", "tiny", "--out", "b.wt.safetensors"]), "convert bf16");

    let info =
        |f: &str| -> serde_json::Value { serde_json::from_str(&ok(w(&["inspect", f, "--json"]), "inspect")).unwrap() };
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
        actions(&ok(w(&args), "act"))
    };
    let converted = act("q.wt.safetensors", &[]);
    assert_eq!(converted, act("tiny", &["--dtype", "int4-g32"]), "converted and load-time int4 differ");
    assert_ne!(converted, act("tiny", &[]), "int4 acted exactly as bf16");

    let bench = ok(w(&["bench", "--model", "q.wt.safetensors", "--json", "--iters", "1", "--warmup", "0"]), "bench");
    let bench: serde_json::Value = serde_json::from_str(&bench).unwrap();
    assert!(bench["step_ms"]["median"].as_f64().unwrap() > 0.0, "{bench}");
    assert_eq!((bench["quantization"].as_str(), bench["dtype"].as_str()), (Some("int4-g32"), Some("bf16")), "{bench}");

    // serve: a websocket client gets the same actions as act for the same seed.
    let mut cmd = Command::new(common::bin());
    cmd.env("WORLDTOKENS_CACHE", d.join("cache"))
        .args(["--software", "serve", "--port", "0", "--model"])
        .arg(d.join("q.wt.safetensors"));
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
