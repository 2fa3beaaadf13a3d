//! Qwen3-VL configs as transformers writes them (4.57.0 `save_pretrained` of a tiny model, and the
//! 5.x `rope_parameters` spelling), the deployed 2B values, and clear refusals.

use worldtokens_loader::{PreprocessConfig, Qwen3VlConfig};

fn fixture(name: &str) -> String {
    std::fs::read_to_string(format!("{}/../tests/fixtures/configs/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

#[test]
fn reads_a_config_written_by_transformers() {
    let c = Qwen3VlConfig::parse(&fixture("qwen3vl-tiny-tf4.57.json")).unwrap();
    assert_eq!(
        (c.text.hidden_size, c.text.num_hidden_layers, c.text.num_attention_heads, c.text.num_key_value_heads),
        (96, 3, 4, 2)
    );
    assert_eq!((c.text.head_dim, c.text.mrope_section, c.text.rope_theta), (24, [4, 4, 4], 5e6));
    assert_eq!((c.vision.depth, c.vision.hidden_size, c.vision.out_hidden_size), (3, 48, 96));
    assert_eq!(c.vision.deepstack_visual_indexes, vec![0, 1]);
    assert_eq!((c.image_token_id, c.vision_start_token_id, c.vision_end_token_id), (900, 902, 903));
}

#[test]
fn reads_the_rope_parameters_spelling() {
    let json = fixture("qwen3vl-tiny-tf4.57.json")
        .replace(r#""rope_scaling": {"#, r#""rope_parameters": {"rope_theta": 1000000.0, "#);
    let c = Qwen3VlConfig::parse(&json).unwrap();
    assert_eq!((c.text.rope_theta, c.text.mrope_section), (1e6, [4, 4, 4]));
}

#[test]
fn the_2b_geometry() {
    let json = r#"{"model_type": "qwen3_vl", "tie_word_embeddings": true,
      "text_config": {"hidden_size": 2048, "intermediate_size": 6144, "num_hidden_layers": 28,
        "num_attention_heads": 16, "num_key_value_heads": 8, "head_dim": 128, "vocab_size": 151936,
        "rms_norm_eps": 1e-6, "rope_theta": 5000000,
        "rope_scaling": {"rope_type": "default", "mrope_section": [24, 20, 20], "mrope_interleaved": true}},
      "vision_config": {"depth": 24, "hidden_size": 1024, "intermediate_size": 4096, "num_heads": 16,
        "out_hidden_size": 2048, "num_position_embeddings": 2304, "deepstack_visual_indexes": [5, 11, 17]}}"#;
    let c = Qwen3VlConfig::parse(json).unwrap();
    assert_eq!(c, Qwen3VlConfig::qwen3_vl_2b(), "the built-in 2B geometry is the parsed 2B config");
    assert_eq!(c.image_token_id, 151655);
    assert_eq!((c.vision.patch_size, c.vision.spatial_merge_size, c.vision.temporal_patch_size), (16, 2, 2));
    assert!(c.tie_word_embeddings);
}

#[test]
fn refuses_what_it_cannot_run() {
    let base = fixture("qwen3vl-tiny-tf4.57.json");
    for (from, to, says) in [
        (r#""model_type": "qwen3_vl","#, r#""model_type": "qwen2_5_vl","#, "qwen2_5_vl"),
        (r#""rope_type": "default""#, r#""rope_type": "yarn""#, "yarn"),
        (r#""mrope_interleaved": true"#, r#""mrope_interleaved": false"#, "non-interleaved"),
        ("\"head_dim\": 24", "\"head_dim\": 32", "must sum to head_dim / 2 = 16"),
        ("\"num_position_embeddings\": 144", "\"num_position_embeddings\": 150", "not a square grid"),
        ("\"hidden_act\": \"silu\"", "\"hidden_act\": \"gelu\"", "hidden_act `gelu`"),
    ] {
        let json = base.replacen(from, to, 1);
        assert_ne!(json, base, "fixture lacks {from}");
        let e = Qwen3VlConfig::parse(&json).unwrap_err().to_string();
        assert!(e.contains(says), "{from} → {e}");
    }
    assert!(Qwen3VlConfig::parse("{").unwrap_err().to_string().contains("not a Qwen3-VL config"));
}

#[test]
fn preprocessor_config() {
    // Qwen3-VL's 390-byte preprocessor_config.json (docs/REFERENCE.md §3.1).
    let json = r#"{"size": {"longest_edge": 16777216, "shortest_edge": 65536}, "patch_size": 16,
      "temporal_patch_size": 2, "merge_size": 2, "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
      "processor_class": "Qwen3VLProcessor", "image_processor_type": "Qwen2VLImageProcessorFast"}"#;
    assert_eq!(PreprocessConfig::parse(json).unwrap(), PreprocessConfig::default());
    let older =
        r#"{"min_pixels": 3136, "max_pixels": 1003520, "patch_size": 14, "merge_size": 2, "temporal_patch_size": 2}"#;
    let c = PreprocessConfig::parse(older).unwrap();
    assert_eq!((c.min_pixels, c.max_pixels, c.patch_size), (3136, 1003520, 14));
    assert!(PreprocessConfig::parse(r#"{"do_normalize": false}"#).unwrap_err().to_string().contains("do_normalize"));
    assert!(PreprocessConfig::parse(r#"{"resample": 2}"#).unwrap_err().to_string().contains("resample = 2"));
    // As transformers saves it (nulls included).
    let saved = std::fs::read_to_string(format!(
        "{}/../tests/fixtures/qwen3vl/tiny-a/preprocessor_config.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let c = PreprocessConfig::parse(&saved).unwrap();
    assert_eq!((c.min_pixels, c.max_pixels), (4096, 16384));
}
