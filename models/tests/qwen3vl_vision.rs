//! The vision tower against transformers 4.57.0 on tiny random Qwen3-VL checkpoints
//! (tests/fixtures/generate_qwen3vl.py): image embeddings and every DeepStack feature.
//! Error measure: max |engine − reference| / RMS of the reference per tensor (`err_over_rms`).
//! Bounds: f32 weights `F32_BOUND`; bf16 weights 2e-2, measured at most 1.55e-2 (tiny-a's image
//! embeddings; tiny-b 1.42e-2), the same in every configuration: the weights themselves are
//! rounded, so this measures storage precision, not kernel error, and leaves 1.3×.

mod common;

use common::{assert_err_over_rms, config_name, each, f32s, fixture, grids, F32_BOUND};
use worldtokens_engine::DType;
use worldtokens_loader::{Checkpoint, Qwen3VlConfig};
use worldtokens_models::qwen3vl::Vision;

#[test]
fn vision_tower_matches_transformers() {
    each(|e| {
        for name in ["tiny-a", "tiny-b"] {
            let dir = fixture(&format!("qwen3vl/{name}"));
            let cfg = Qwen3VlConfig::open(&dir).unwrap();
            let ck = std::sync::Arc::new(Checkpoint::open(&dir).unwrap());
            let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
            let want = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let grids = grids(&want);
            let pixels = f32s(&want.tensor("pixel_values").unwrap());
            for (dtype, bound) in [(DType::F32, F32_BOUND), (DType::BF16, 2e-2)] {
                let vision = Vision::load(e, &ck, &cfg.vision, dtype).unwrap();
                let mut rec = e.recorder();
                let io = vision.record(&mut rec, &grids).unwrap();
                let outs: Vec<usize> =
                    std::iter::once(&io.image_embeds).chain(&io.deepstack).map(|t| rec.output(t).unwrap()).collect();
                let graph = rec.finish().unwrap();
                e.write(&io.pixel_values, &pixels).unwrap();
                let report = graph.run().unwrap();
                let names: Vec<String> = std::iter::once("vision.image_embeds".to_string())
                    .chain((0..io.deepstack.len()).map(|j| format!("vision.deepstack.{j}")))
                    .collect();
                for (o, key) in outs.iter().zip(&names) {
                    let what = format!("{name} {} [{}] {key}", dtype.name(), config_name(e));
                    assert_err_over_rms(&what, &report.outputs[*o], &f32s(&want.tensor(key).unwrap()), bound);
                }
            }
        }
    });
}
