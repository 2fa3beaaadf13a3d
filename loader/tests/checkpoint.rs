//! Safetensors checkpoints written in the real format (with the `safetensors` crate): single file,
//! sharded folder with an index, dtype conversion, and errors that name keys and shapes.

use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use worldtokens_loader::{Checkpoint, FileDtype};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("worldtokens-loader-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
    let views: HashMap<String, TensorView> =
        tensors.iter().map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize_to_file(&views, None, path).unwrap();
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn single_file_and_folder() {
    let dir = tmp("single");
    let bf: Vec<u8> = [1.5f32, -2.0, 0.25].iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()).collect();
    let hf: Vec<u8> = [3.0f32, 65504.0].iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect();
    write(
        &dir.join("model.safetensors"),
        &[
            ("model.visual.pos_embed.weight", Dtype::F32, vec![2, 2], f32s(&[1.0, 2.0, 3.0, 4.0])),
            ("model.language_model.norm.weight", Dtype::BF16, vec![3], bf),
            ("half", Dtype::F16, vec![2], hf),
        ],
    );
    for ck in [Checkpoint::open(&dir).unwrap(), Checkpoint::open(&dir.join("model.safetensors")).unwrap()] {
        assert_eq!(ck.names(), ["half", "model.language_model.norm.weight", "model.visual.pos_embed.weight"]);
        let t = ck.require("model.visual.pos_embed.weight", &[2, 2]).unwrap();
        assert_eq!((t.dtype, t.to_f32().unwrap()), (FileDtype::F32, vec![1.0, 2.0, 3.0, 4.0]));
        assert_eq!(ck.get("model.language_model.norm.weight").unwrap().to_f32().unwrap(), vec![1.5, -2.0, 0.25]);
        assert_eq!(ck.get("half").unwrap().to_f32().unwrap(), vec![3.0, 65504.0]);

        let e = ck.require("model.visual.blocks.0.attn.qkv.weight", &[3072, 1024]).unwrap_err().to_string();
        assert!(e.contains("model.visual.blocks.0.attn.qkv.weight") && e.contains("[3072, 1024]"), "{e}");
        let e = ck.require("model.visual.pos_embed.weight", &[2304, 1024]).unwrap_err().to_string();
        assert!(e.contains("[2, 2]") && e.contains("[2304, 1024]"), "{e}");
    }
}

#[test]
fn sharded_folder_with_index() {
    let dir = tmp("sharded");
    write(&dir.join("model-00001-of-00002.safetensors"), &[("a.weight", Dtype::F32, vec![2], f32s(&[1.0, 2.0]))]);
    write(&dir.join("model-00002-of-00002.safetensors"), &[("b.weight", Dtype::F32, vec![1], f32s(&[3.0]))]);
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        r#"{"metadata": {"total_size": 12}, "weight_map": {"a.weight": "model-00001-of-00002.safetensors", "b.weight": "model-00002-of-00002.safetensors"}}"#,
    )
    .unwrap();
    let ck = Checkpoint::open(&dir).unwrap();
    assert_eq!(ck.names(), ["a.weight", "b.weight"]);
    assert_eq!(ck.get("b.weight").unwrap().to_f32().unwrap(), vec![3.0]);
    assert!(ck.file_of("b.weight").unwrap().ends_with("model-00002-of-00002.safetensors"));
}

#[test]
fn bad_files_say_what_is_wrong() {
    let dir = tmp("bad");
    let e = Checkpoint::open(&dir).err().unwrap().to_string();
    assert!(e.contains("no model.safetensors"), "{e}");
    let corrupt = dir.join("model.safetensors");
    std::fs::write(&corrupt, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json").unwrap();
    let e = Checkpoint::open(&dir).err().unwrap().to_string();
    assert!(e.contains("not a valid safetensors file") && e.contains("model.safetensors"), "{e}");
    // A truncated file: the header promises more data than there is.
    write(&corrupt, &[("w", Dtype::F32, vec![1000], f32s(&vec![0.5; 1000]))]);
    let bytes = std::fs::read(&corrupt).unwrap();
    std::fs::write(&corrupt, &bytes[..bytes.len() - 100]).unwrap();
    assert!(Checkpoint::open(&dir).is_err(), "a truncated file must be refused");
    // The same tensor in two shards.
    let a = dir.join("x.safetensors");
    let b = dir.join("y.safetensors");
    write(&a, &[("w", Dtype::F32, vec![1], f32s(&[1.0]))]);
    write(&b, &[("w", Dtype::F32, vec![1], f32s(&[2.0]))]);
    let e = Checkpoint::open_files(&[a, b]).err().unwrap().to_string();
    assert!(e.contains("`w` is also in another shard"), "{e}");
}
