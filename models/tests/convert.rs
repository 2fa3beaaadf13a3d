//! Conversion to the engine's format: a source package and its starVLA-style framework twin
//! (`.safetensors`, keys under `qwen_vl_interface.model.`, with the tied `lm_head` and a
//! training-only branch) convert to the same tensors; the converted baseline (`qwen_gr00t`) acts like
//! its source; and every bad tensor is refused with a message naming it, leaving no output file.

mod common;

use common::package::{baseline_package, package};
use common::{assert_err_over_rms, config_name, each, f32s, fixture, tiny_a_views, F32_BOUND};
use safetensors::tensor::{Dtype, TensorView};
use std::path::{Path, PathBuf};
use worldtokens_engine::DType;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};
use worldtokens_models::tools::convert::convert;

type Tensor = (String, Dtype, Vec<usize>, Vec<u8>);

fn read_all(path: &Path) -> Vec<Tensor> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<Tensor> =
        st.tensors().into_iter().map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn write_all(path: &Path, tensors: &[Tensor]) {
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

fn out(dir: &Path, name: &str) -> PathBuf {
    dir.join(name)
}

#[test]
fn framework_checkpoint_and_source_package_convert_alike() {
    let dir = package("convert-framework");
    let from_source = out(&dir, "a.wt.safetensors");
    let report = convert(&dir, None, &from_source, StoreDtype::BF16, None, &mut |_, _| {}).unwrap();
    assert!(report.dropped.is_empty(), "{:?}", report.dropped);
    // The framework twin: the VLM under qwen_vl_interface.model., lm_head tied, a world-model branch.
    let mut tensors = Vec::new();
    for (n, d, s, b) in read_all(&dir.join("model.safetensors")) {
        if n == "model.language_model.embed_tokens.weight" {
            tensors.push(("qwen_vl_interface.model.lm_head.weight".to_string(), d, s.clone(), b.clone()));
        }
        tensors.push((format!("qwen_vl_interface.model.{n}"), d, s, b));
    }
    tensors.extend(read_all(&dir.join("policy.safetensors")));
    tensors.push(("world_model.head.weight".into(), Dtype::F32, vec![2, 2], vec![0; 16]));
    let run = dir.join("run");
    std::fs::create_dir_all(run.join("checkpoints")).unwrap();
    for f in
        ["config.json", "tokenizer.json", "preprocessor_config.json", "policy_config.json", "dataset_statistics.json"]
    {
        std::fs::copy(dir.join(f), run.join(f)).unwrap();
    }
    let ckpt = run.join("checkpoints/steps_10_model.safetensors");
    write_all(&ckpt, &tensors);
    // Configs found in the checkpoint's parent folder, as starVLA lays a run out.
    let from_framework = out(&dir, "b.wt.safetensors");
    let report = convert(&ckpt, None, &from_framework, StoreDtype::BF16, None, &mut |_, _| {}).unwrap();
    let mut dropped: Vec<&str> = report.dropped.iter().map(|(n, _)| n.as_str()).collect();
    dropped.sort();
    assert_eq!(dropped, ["qwen_vl_interface.model.lm_head.weight", "world_model.head.weight"]);
    assert!(report.dropped.iter().any(|(_, why)| why.contains("training-only")));
    assert_eq!(read_all(&from_source), read_all(&from_framework), "the two sources convert differently");
    // The converted file stores matrices in bf16, vectors and the learned tables in f32, and the
    // host-side tables in their source dtype.
    for (n, d, s, _) in read_all(&from_source) {
        let want = if n.ends_with("embed_tokens.weight") || n.ends_with("pos_embed.weight") {
            Dtype::F32 // the fixture package is f32
        } else if s.len() >= 2
            && !n.ends_with("queries")
            && !n.contains("future_tokens")
            && !n.contains("position_embedding")
        {
            Dtype::BF16
        } else {
            Dtype::F32
        };
        assert_eq!(d, want, "{n}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn converted_baseline_acts_like_its_source() {
    each(|e| {
        let dir = baseline_package("convert-baseline");
        let file = out(&dir, "baseline.wt.safetensors");
        convert(&dir, None, &file, StoreDtype::F32, None, &mut |_, _| {}).unwrap();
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
        let mut got = Vec::new();
        for path in [&dir, &file] {
            let policy = Policy::load(e, path, DType::F32).unwrap();
            let chunk = policy.compile(e, &CompileOptions::new(&sizes)).unwrap().act(e, &obs).unwrap();
            got.push(chunk.normalized);
        }
        assert_eq!(got[0], got[1], "converted and source baseline differ");
        let what = format!("converted baseline [{}] actions", config_name(e));
        assert_err_over_rms(&what, &got[1], &f32s(&want.tensor("actions").unwrap()), F32_BOUND);
        std::fs::remove_dir_all(&dir).unwrap();
    });
}

#[test]
fn bad_tensors_are_refused_by_name() {
    let dir = package("convert-bad");
    let good = read_all(&dir.join("policy.safetensors"));
    const KEY: &str = "action_model.model.proj_out_2.weight";
    type Edit = Box<dyn Fn(&mut Vec<Tensor>)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "missing",
            Box::new(|t| t.retain(|x| x.0 != KEY)),
            "missing tensor `action_model.model.proj_out_2.weight` (expected shape [40, 48])",
        ),
        (
            "shape",
            Box::new(|t| {
                let x = t.iter_mut().find(|x| x.0 == KEY).unwrap();
                x.2 = vec![48, 40];
            }),
            "has shape [48, 40], expected [40, 48]",
        ),
        (
            "dtype",
            Box::new(|t| {
                let x = t.iter_mut().find(|x| x.0 == KEY).unwrap();
                x.1 = Dtype::I32;
            }),
            "weights must be f32, f16, bf16 or f64",
        ),
        (
            "nan",
            Box::new(|t| {
                let x = t.iter_mut().find(|x| x.0 == KEY).unwrap();
                x.3[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
            }),
            "non-finite value (NaN or infinity) at element 10",
        ),
    ];
    for (name, edit, says) in cases {
        let mut t = good.clone();
        edit(&mut t);
        write_all(&dir.join("policy.safetensors"), &t);
        let target = out(&dir, &format!("{name}.wt.safetensors"));
        let msg = convert(&dir, None, &target, StoreDtype::BF16, None, &mut |_, _| {}).unwrap_err().to_string();
        assert!(msg.contains(says), "{name}: {msg}");
        assert!(!target.exists(), "{name}: an output file was left behind");
        let partial = out(&dir, &format!("{name}.wt.safetensors.partial"));
        assert!(!partial.exists(), "{name}: a partial file was left behind");
    }
    // A finite f32 value that f16 cannot hold is refused, not written as infinity.
    let mut t = good.clone();
    let x = t.iter_mut().find(|x| x.0 == KEY).unwrap();
    x.3[0..4].copy_from_slice(&70000f32.to_le_bytes());
    write_all(&dir.join("policy.safetensors"), &t);
    let target = out(&dir, "f16.wt.safetensors");
    let msg = convert(&dir, None, &target, StoreDtype::F16, None, &mut |_, _| {}).unwrap_err().to_string();
    assert!(msg.contains("element 0 (70000) overflows f16"), "{msg}");
    assert!(!target.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
