//! A synthesized random checkpoint is a valid checkpoint in the real layout: it loads with the real
//! loader, every manifest tensor is present with its shape and dtype, and a forward stays finite.

mod common;

use common::{each, fixture};
use std::sync::Arc;
use worldtokens_engine::DType;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_loader::{Checkpoint, FileDtype, Qwen3VlConfig};
use worldtokens_models::layers::WeightSpec;
use worldtokens_models::qwen3vl::{manifest::manifest, Text, Vision, VisionFeatures};
use worldtokens_models::tools::synth::random_checkpoint;

#[test]
fn synthesized_checkpoint_loads_and_runs() {
    let cfg = Qwen3VlConfig::open(&fixture("qwen3vl/tiny-b")).unwrap();
    let path = std::env::temp_dir().join(format!("wt-synth-{}.safetensors", std::process::id()));
    let m = manifest(&cfg).unwrap();
    random_checkpoint(&path, &m, StoreDtype::BF16, 7, &mut |_| {}).unwrap();
    let ck = Arc::new(Checkpoint::open(&path).unwrap());
    for w in &m {
        let t = ck.require(&w.key, &w.shape).unwrap();
        assert_eq!(t.dtype, FileDtype::BF16, "{}", w.key);
    }
    each(|e| {
        let vision = Vision::load(e, &ck, &cfg.vision, DType::BF16).unwrap();
        let text = Text::load(e, ck.clone(), &cfg.text, DType::BF16).unwrap();
        let grids = [[1, 4, 4]];
        let mut rec = e.recorder();
        let vio = vision.record(&mut rec, &grids).unwrap();
        let positions: Vec<usize> = (1..5).collect();
        let feats =
            VisionFeatures { image_embeds: &vio.image_embeds, deepstack: &vio.deepstack, positions: &positions };
        let tio = text.record(&mut rec, 8, Some(feats), false, None).unwrap();
        let out = rec.output(&tio.hidden_normed).unwrap();
        let g = rec.finish().unwrap();
        e.write(&vio.pixel_values, &vec![0.25; vio.pixel_values.len()]).unwrap();
        e.write(&tio.embeds, &text.embed(&[1, 2, 3, 4, 5, 6, 7, 8]).unwrap()).unwrap();
        e.write(&tio.rope_cos, &vec![1.0; tio.rope_cos.len()]).unwrap();
        e.write(&tio.rope_sin, &vec![0.0; tio.rope_sin.len()]).unwrap();
        let r = g.run().unwrap();
        assert!(r.outputs[out].iter().all(|v| v.is_finite()));
        assert!(r.outputs[out].iter().any(|&v| v != 0.0));
    });
    std::fs::remove_file(&path).unwrap();
}

/// The presets' geometry: `full` is the paper's (the DiT-B head's parameter count is the one
/// docs/REFERENCE.md §8.1 gives, as verified against starVLA), and every preset's tokenizer matches its
/// config's special-token ids.
#[test]
fn presets_have_the_documented_geometry() {
    use worldtokens_models::tools::presets::{policy_manifest, preset, PRESETS};
    let count = |m: &[WeightSpec], prefix: &str| -> usize {
        m.iter().filter(|w| w.key.starts_with(prefix)).map(WeightSpec::elements).sum()
    };
    let full = preset("full").unwrap();
    assert_eq!(count(&manifest(&full.vlm).unwrap(), "model."), 2_127_532_032);
    let with_state = worldtokens_loader::PolicyConfig {
        action_head: worldtokens_loader::policy::HeadSizes { state_dim: 7, ..full.policy.action_head.clone() },
        ..full.policy.clone()
    };
    let m = policy_manifest(&full.vlm, &with_state).unwrap();
    assert_eq!(count(&m, "action_model.model."), 150_740_992, "DiT-B");
    assert_eq!(count(&m, "action_model."), 155_181_319, "the whole head with a 7-D state encoder");
    // 256 × 2048 queries; per block four LayerNorms (2 × 2048 each), eight 2048² projections with
    // biases and a 2048 → 2048 → 2048 FFN; the output norm.
    let block = 4 * 2 * 2048 + 8 * (2048 * 2048 + 2048) + 2 * (2048 * 2048 + 2048);
    assert_eq!(count(&m, "world_adapter."), 256 * 2048 + 12 * block + 2 * 2048, "the adapter at the paper's geometry");
    for name in PRESETS {
        let p = preset(name).unwrap();
        let tok = worldtokens_loader::Tokenizer::parse(include_str!(
            "../../tests/fixtures/tokenizer/qwen-2048/tokenizer.json"
        ))
        .unwrap();
        assert_eq!(tok.token_id("<|image_pad|>"), Some(p.vlm.image_token_id), "{name}");
        assert_eq!(tok.token_id("<|vision_start|>"), Some(p.vlm.vision_start_token_id), "{name}");
        assert!(p.vlm.text.vocab_size >= tok.vocab_size(), "{name}");
        assert_eq!(
            worldtokens_loader::Qwen3VlConfig::parse(&p.vlm.to_json()).unwrap(),
            p.vlm,
            "{name}: config.json round trip"
        );
    }
    assert!(preset("huge").unwrap_err().to_string().contains("full, small, tiny"));
}
