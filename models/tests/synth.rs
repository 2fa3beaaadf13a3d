//! A synthesized random checkpoint is a valid checkpoint in the real layout: it loads with the real
//! loader, every manifest tensor is present with its shape and dtype, and a forward stays finite.

mod common;

use common::{engine, fixture};
use std::sync::Arc;
use worldtokens_engine::DType;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_loader::{Checkpoint, FileDtype, Qwen3VlConfig};
use worldtokens_models::qwen3vl::{manifest::manifest, Text, Vision, VisionFeatures};
use worldtokens_models::synth::random_checkpoint;

#[test]
fn synthesized_checkpoint_loads_and_runs() {
    let cfg = Qwen3VlConfig::open(&fixture("qwen3vl/tiny-b")).unwrap();
    let path = std::env::temp_dir().join(format!("wt-synth-{}.safetensors", std::process::id()));
    let m = manifest(&cfg);
    random_checkpoint(&path, &m, StoreDtype::BF16, 7, &mut |_| {}).unwrap();
    let ck = Arc::new(Checkpoint::open(&path).unwrap());
    for (k, s) in &m {
        let t = ck.expect(k, s).unwrap();
        assert_eq!(t.dtype, FileDtype::BF16, "{k}");
    }
    let e = engine();
    let vision = Vision::load(&e, &ck, &cfg.vision, DType::BF16).unwrap();
    let text = Text::load(&e, ck.clone(), &cfg.text, DType::BF16).unwrap();
    let grids = [[1, 4, 4]];
    let mut rec = e.recorder();
    let vio = vision.record(&mut rec, &grids).unwrap();
    let positions: Vec<usize> = (1..5).collect();
    let feats = VisionFeatures { image_embeds: &vio.image_embeds, deepstack: &vio.deepstack, positions: &positions };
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
    std::fs::remove_file(&path).unwrap();
}
