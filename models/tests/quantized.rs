//! Quantized policies end to end on the tiny fixture package: `convert` with int8 and int4 writes
//! each selected matrix as integers and `<key>_scale` (fused layers' parts in one format), the
//! converted file acts exactly as the same quantization applied while loading the 16-bit package,
//! close to the unquantized policy, and a malformed quantized file is refused naming the tensor.
//!
//! The closeness bound here is loose on purpose (random weights, 8 actions): the fidelity of the
//! formats is measured on the paper's geometry by `benches/quantization.sh` (docs/BENCHMARKS.md).

mod common;

use common::package::package;
use common::{err_over_rms, tiny_a_views};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::Path;
use worldtokens_engine::{DType, Engine};
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::layers::Quantization;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};
use worldtokens_models::tools::convert::convert;

type Tensor = (String, Dtype, Vec<usize>, Vec<u8>);

/// A safetensors file's tensors and metadata.
fn read(path: &Path) -> (Vec<Tensor>, HashMap<String, String>) {
    let bytes = std::fs::read(path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensors().into_iter().map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec())).collect();
    (t, meta.metadata().clone().unwrap_or_default())
}

fn write(path: &Path, tensors: &[Tensor], meta: &HashMap<String, String>) {
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    let _ = std::fs::remove_file(path);
    safetensors::serialize_to_file(views, Some(meta.clone()), path).unwrap();
}

fn actions(e: &Engine, path: &Path, dtype: DType) -> worldtokens_models::Result<Vec<f32>> {
    let (views, sizes) = tiny_a_views();
    let noise: Vec<f32> = (0..8 * 7).map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0).collect();
    let state = [0.1, -0.2, 0.3, 0.0, 0.5];
    let obs = Observation {
        images: &views,
        instruction: "put the black bowl on the plate",
        state: Some(&state),
        noise: Some(&noise),
        prefix: None,
    };
    let policy = Policy::load(e, path, dtype)?;
    Ok(policy.compile(e, &CompileOptions { with_state: true, ..CompileOptions::new(&sizes) })?.act(e, &obs)?.normalized)
}

#[test]
fn converted_and_load_time_quantization_agree_and_stay_close() {
    let e: &Engine = common::engine(common::Setup::Features);
    let dir = package("quantized-e2e");
    let plain = actions(e, &dir, DType::BF16).unwrap();
    for (format, keep, bound) in [
        (DType::Int8, vec![], 0.05),
        (DType::Int4 { group: 32 }, vec![], 0.3),
        (DType::Int4 { group: 32 }, vec!["action_model.*".to_string()], 0.3),
    ] {
        let q = Quantization::new(format, keep.clone()).unwrap();
        let file = dir.join(format!("{}-{}.wt.safetensors", format.name(), keep.len()));
        let report = convert(&dir, None, &file, StoreDtype::BF16, Some(&q), &mut |_, _| {}).unwrap();
        // int4 groups of 32 divide few of the fixture's widths (48, 56); int8 takes every matrix.
        let least = if format == DType::Int8 { 40 } else { 4 };
        assert!(report.quantized >= least, "{format:?}: only {} matrices quantized", report.quantized);
        let (tensors, meta) = read(&file);
        assert_eq!(meta.get("worldtokens.quantization").map(String::as_str), Some(format.name()));
        let by_name: HashMap<&str, &Tensor> = tensors.iter().map(|t| (t.0.as_str(), t)).collect();
        // Every integer tensor has its scales; the patch embedding and the kept part stay bf16.
        for (n, d, s, _) in &tensors {
            if matches!(d, Dtype::I8 | Dtype::U8) {
                let scale = by_name.get(format!("{n}_scale").as_str()).unwrap_or_else(|| panic!("{n} has no scales"));
                assert_eq!(scale.1, Dtype::F32);
                assert_eq!(scale.2[0], s[0], "{n}");
                assert!(keep.is_empty() || !n.starts_with("action_model."), "{n} was to be kept");
            }
        }
        assert_eq!(by_name["model.visual.patch_embed.proj.weight"].1, Dtype::BF16);
        // The parts of one fused layer (q | k | v of a block) share their format.
        let qkv = ["q_proj", "k_proj", "v_proj"]
            .map(|p| by_name[format!("model.language_model.layers.0.self_attn.{p}.weight").as_str()].1);
        assert!(qkv.iter().all(|d| *d == qkv[0]), "{qkv:?}");
        let converted = actions(e, &file, DType::BF16).unwrap();
        if keep.is_empty() {
            // The same integers and scales, whether written by convert or made while loading.
            assert_eq!(converted, actions(e, &dir, format).unwrap(), "{format:?}: converted vs load-time");
        }
        let err = err_over_rms(&converted, &plain.iter().map(|&v| v as f64).collect::<Vec<_>>());
        assert!(err < bound, "{format:?} keep {keep:?}: actions {err:.3e} of the bf16 RMS (bound {bound})");
        assert!(err > 0.0, "{format:?}: nothing was quantized");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn malformed_quantized_files_are_refused_by_name() {
    let e: &Engine = common::engine(common::Setup::Features);
    let dir = package("quantized-bad");
    let q = Quantization::new(DType::Int8, vec![]).unwrap();
    let good = dir.join("good.wt.safetensors");
    convert(&dir, None, &good, StoreDtype::BF16, Some(&q), &mut |_, _| {}).unwrap();
    let (tensors, meta) = read(&good);
    const KEY: &str = "action_model.model.proj_out_2.weight";
    const FUSED: &str = "model.language_model.layers.0.self_attn.k_proj.weight";
    type Edit = Box<dyn Fn(&mut Vec<Tensor>, &mut HashMap<String, String>)>;
    let find = |t: &mut Vec<Tensor>, n: &str| t.iter().position(|x| x.0 == n).unwrap();
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "nan scale",
            Box::new(move |t, _| {
                let i = find(t, &format!("{KEY}_scale"));
                t[i].3[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
            }),
            "`action_model.model.proj_out_2.weight`: scale 1 is NaN",
        ),
        (
            "no scales",
            Box::new(move |t, _| t.retain(|x| x.0 != format!("{KEY}_scale"))),
            "its scales `action_model.model.proj_out_2.weight_scale` are missing",
        ),
        (
            "packed shape",
            Box::new(move |t, _| {
                let i = find(t, KEY);
                let (rows, cols) = (t[i].2[0], t[i].2[1]);
                t[i].2 = vec![cols, rows];
            }),
            "quantized tensor `action_model.model.proj_out_2.weight`",
        ),
        (
            "fused part in bf16",
            Box::new(move |t, _| {
                let i = find(t, FUSED);
                let s = t[i].2.clone();
                t[i] = (FUSED.into(), Dtype::BF16, s.clone(), vec![0; 2 * s[0] * s[1]]);
                t.retain(|x| x.0 != format!("{FUSED}_scale"));
            }),
            "tensor `model.language_model.layers.0.self_attn.k_proj.weight` is stored as BF16, but the file's quantization plan gives it int8",
        ),
        (
            "unknown format",
            Box::new(|_, m| {
                m.insert("worldtokens.quantization".into(), "int3".into());
            }),
            "metadata `worldtokens.quantization` = `int3`",
        ),
        (
            "int4 group",
            Box::new(move |t, m| {
                m.insert("worldtokens.quantization".into(), "int4-g32".into());
                let _ = t;
            }),
            "holds I8 integers, but the file's quantization plan keeps this matrix in bf16",
        ),
    ];
    for (name, edit, says) in cases {
        let (mut t, mut m) = (tensors.clone(), meta.clone());
        edit(&mut t, &mut m);
        let file = dir.join("bad.wt.safetensors");
        write(&file, &t, &m);
        let msg = match actions(e, &file, DType::BF16) {
            Ok(_) => panic!("{name}: the malformed file loaded"),
            Err(err) => err.to_string(),
        };
        assert!(msg.contains(says), "{name}: {msg}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn guidance_needs_an_unquantized_action_expert() {
    let e: &Engine = common::engine(common::Setup::Features);
    let dir = package("quantized-guided");
    let (_, sizes) = tiny_a_views();
    for (keep, ok) in [(vec![], false), (vec!["action_model.*".to_string()], true)] {
        let q = Quantization::new(DType::Int8, keep).unwrap();
        let file = dir.join(format!("g{ok}.wt.safetensors"));
        convert(&dir, None, &file, StoreDtype::BF16, Some(&q), &mut |_, _| {}).unwrap();
        let policy = Policy::load(e, &file, DType::BF16).unwrap();
        let r = policy.compile(e, &CompileOptions { guidance: true, ..CompileOptions::new(&sizes) });
        match (r, ok) {
            (Ok(_), true) => {}
            (Err(err), false) => assert!(err.to_string().contains("--keep"), "{err}"),
            (r, _) => panic!("guidance with keep={ok}: {:?}", r.err()),
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
