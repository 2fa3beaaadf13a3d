//! A tiny policy package assembled from the fixtures (tiny-a's Qwen3-VL, adapter-a, head-a, a
//! policy_config.json and dataset_statistics.json) in a fresh temporary folder, for the model and
//! CLI tests.

use crate::fixture;
use std::path::{Path, PathBuf};
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};
use worldtokens_loader::Checkpoint;

fn folder(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("wt-policy-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let vlm = fixture("qwen3vl/tiny-a");
    for f in ["config.json", "model.safetensors", "tokenizer.json", "preprocessor_config.json"] {
        std::fs::copy(vlm.join(f), dir.join(f)).unwrap();
    }
    dir
}

/// policy.safetensors = these fixtures' tensors in one file.
fn merge(dir: &Path, parts: &[&str]) {
    let parts: Vec<Checkpoint> =
        parts.iter().map(|p| Checkpoint::open(&fixture(&format!("policy/{p}/policy.safetensors"))).unwrap()).collect();
    let mut specs = Vec::new();
    for ck in &parts {
        for n in ck.names() {
            specs.push(Spec { name: n.to_string(), shape: ck.get(n).unwrap().shape.to_vec(), dtype: StoreDtype::F32 });
        }
    }
    let mut w = Writer::create(&dir.join("policy.safetensors"), specs, &[]).unwrap();
    for ck in &parts {
        for n in ck.names() {
            w.write_next(&ck.get(n).unwrap().to_f32().unwrap()).unwrap();
        }
    }
    w.finish().unwrap();
}

/// The matched baseline (qwen_gr00t): tiny-a's VLM and head-b (legacy all-cross DiT, no state,
/// 3 steps) reading the VLM features directly; no adapter, no statistics.
pub fn baseline_package(tag: &str) -> PathBuf {
    let dir = folder(tag);
    merge(&dir, &["head-b"]);
    std::fs::write(
        dir.join("policy_config.json"),
        r#"{"architecture": "qwen_gr00t", "vlm_features": "last_prenorm",
            "action_head": {"hidden_size": 32, "num_heads": 2, "num_layers": 3, "output_dim": 24, "mlp_hidden_size": 40,
                            "ffn_size": 128, "interleave_self_attention": false, "num_future_tokens": 4, "max_seq_len": 16,
                            "action_dim": 7, "state_dim": 0, "action_horizon": 8, "num_inference_steps": 3},
            "cameras": ["agentview", "wrist"], "prompt": "{instruction}"}"#,
    )
    .unwrap();
    dir
}

/// Assemble the package under a temporary folder named after `tag`.
pub fn package(tag: &str) -> PathBuf {
    let dir = folder(tag);
    merge(&dir, &["adapter-a", "head-a"]);
    std::fs::write(
        dir.join("policy_config.json"),
        r#"{"architecture": "world_tokens", "vlm_features": "last_prenorm",
            "world_adapter": {"num_queries": 12, "num_layers": 2, "hidden_size": 48, "num_heads": 4, "ffn_size": 56, "norm_eps": 1e-5},
            "action_head": {"hidden_size": 48, "num_heads": 4, "num_layers": 4, "output_dim": 40, "mlp_hidden_size": 56,
                            "interleave_self_attention": true, "num_future_tokens": 6, "max_seq_len": 32, "action_dim": 7,
                            "state_dim": 5, "action_horizon": 8, "num_inference_steps": 4},
            "cameras": ["agentview", "wrist"], "prompt": "{instruction}"}"#,
    )
    .unwrap();
    std::fs::write(
        dir.join("dataset_statistics.json"),
        r#"{"tiny": {"action": {"min": [-1, -1, -1, -2, -2, -2, 0], "max": [1, 1, 1, 2, 2, 2, 1],
                                "mask": [true, true, true, true, true, true, false]}}}"#,
    )
    .unwrap();
    dir
}
