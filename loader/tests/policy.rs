//! `policy_config.json` (defaults, every field, refusals) and `dataset_statistics.json`
//! (dataset selection, both normalization modes, the gripper mask).

use worldtokens_loader::{ActionStatistics, Architecture, NormMode, PolicyConfig, VlmFeatures};

#[test]
fn defaults_are_the_papers() {
    let c = PolicyConfig::parse("{}").unwrap();
    assert_eq!(c.architecture, Architecture::WorldTokens);
    assert_eq!(c.vlm_features, VlmFeatures::LastPrenorm);
    assert_eq!((c.world_adapter.num_queries, c.world_adapter.num_layers, c.world_adapter.hidden_size), (256, 12, 2048));
    assert_eq!((c.action_head.hidden_size, c.action_head.num_layers, c.action_head.ffn_size), (768, 16, 3072));
    assert_eq!((c.action_head.action_horizon, c.action_head.num_inference_steps, c.action_head.state_dim), (8, 4, 0));
    assert_eq!(c.cameras, ["primary", "wrist"]);
    assert_eq!(c.prompt_for("open the drawer"), "open the drawer");
    assert_eq!((c.normalization_mode, c.statistics_file.as_str()), (NormMode::MinMax, "dataset_statistics.json"));
}

#[test]
fn every_field() {
    let c = PolicyConfig::parse(
        r#"{"architecture": "qwen_gr00t", "vlm_features": {"layer": 12},
            "world_adapter": {"num_queries": 64, "num_layers": 2, "hidden_size": 512, "num_heads": 4, "ffn_size": 1024, "norm_eps": 1e-6},
            "action_head": {"hidden_size": 256, "num_heads": 4, "num_layers": 4, "output_dim": 128, "mlp_hidden_size": 64,
                            "interleave_self_attention": false, "num_future_tokens": 0, "max_seq_len": 64, "action_dim": 14,
                            "state_dim": 9, "action_horizon": 16, "num_inference_steps": 10},
            "cameras": ["agentview", "wrist", "side"], "image_size": [224, 224],
            "prompt": "Your task is {instruction}.",
            "action_normalization": {"mode": "q99", "stats": "stats.json", "dataset": "libero_10"}}"#,
    )
    .unwrap();
    assert_eq!((c.architecture, c.vlm_features), (Architecture::QwenGr00t, VlmFeatures::Layer(12)));
    assert_eq!(c.world_adapter.norm_eps, 1e-6);
    assert!(!c.action_head.interleave_self_attention);
    assert_eq!((c.action_head.ffn_size, c.action_head.action_dim, c.action_head.num_inference_steps), (1024, 14, 10));
    assert_eq!(c.image_size, Some([224, 224]));
    assert_eq!(c.prompt_for("stack the cups"), "Your task is stack the cups.");
    assert_eq!((c.normalization_mode, c.statistics_dataset.as_deref()), (NormMode::Q99, Some("libero_10")));
    assert_eq!(
        PolicyConfig::parse(r#"{"vlm_features": "last_normed"}"#).unwrap().vlm_features,
        VlmFeatures::LastNormed
    );
}

#[test]
fn refusals_say_why() {
    for (json, says) in [
        (r#"{"architecture": "openvla"}"#, "openvla"),
        (r#"{"vlm_features": "middle"}"#, "middle"),
        (r#"{"action_head": {"hidden_size": 768, "ffn_size": 2048}}"#, "4 × hidden_size"),
        (r#"{"prompt": "no placeholder"}"#, "{instruction}"),
        (r#"{"action_normalization": {"mode": "zscore"}}"#, "zscore"),
        (r#"{"action_head": {"num_inference_steps": 0}}"#, "positive"),
        ("[1, 2]", "not a policy config"),
    ] {
        let e = PolicyConfig::parse(json).unwrap_err().to_string();
        assert!(e.contains(says), "{json}: {e}");
    }
}

const STATS: &str = r#"{
  "libero_10": {"action": {"min": [-1, -2, 0], "max": [1, 2, 10], "q01": [-0.5, -1, 1], "q99": [0.5, 1, 9],
                           "mask": [true, true, false]}, "num_transitions": 10},
  "bridge": {"action": {"min": [0, 0, 0], "max": [1, 1, 1]}}
}"#;

#[test]
fn statistics_and_unnormalization() {
    let s = ActionStatistics::parse(STATS, Some("libero_10"), 3).unwrap();
    let mut a = vec![0.0, 1.0, 0.3, -1.0, -1.0, -0.7];
    s.unnormalize(NormMode::MinMax, &mut a);
    assert_eq!(a, vec![0.0, 2.0, 0.3, -1.0, -2.0, -0.7], "min_max, gripper untouched");
    let mut a = vec![1.0, 0.0, 0.5];
    s.unnormalize(NormMode::Q99, &mut a);
    assert_eq!(a, vec![0.5, 0.0, 0.5]);
    let b = ActionStatistics::parse(STATS, Some("bridge"), 3).unwrap();
    assert_eq!((b.mask.clone(), b.q99.clone()), (vec![true; 3], vec![1.0; 3]), "q99 falls back to min/max");
    let e = ActionStatistics::parse(STATS, None, 3).unwrap_err().to_string();
    assert!(e.contains("2 datasets") && e.contains("action_normalization.dataset"), "{e}");
    let e = ActionStatistics::parse(STATS, Some("libero_10"), 7).unwrap_err().to_string();
    assert!(e.contains("3 values for action_dim 7"), "{e}");
    let e = ActionStatistics::parse(STATS, Some("droid"), 3).unwrap_err().to_string();
    assert!(e.contains("droid") && e.contains("libero_10"), "{e}");
    let single = r#"{"only": {"action": {"min": [0], "max": [2]}}}"#;
    assert_eq!(ActionStatistics::parse(single, None, 1).unwrap().max, vec![2.0]);
}
