//! The whole Qwen3-VL forward (vision tower → image scatter → language model with DeepStack and
//! MRoPE) against transformers 4.57.0 on tiny random checkpoints, stage by stage: position ids
//! exactly, then the residual stream after every layer, the pre-final-norm output (what starVLA's
//! Qwen-GR00T reads) and the normed output. Error measure: max |engine − reference| /
//! RMS of the reference per tensor (`err_over_rms`). Bounds: f32 weights `F32_BOUND`; bf16 weights
//! (storage precision: the reference keeps f32 weights, so the error is the rounding's and the same
//! in every configuration) per checkpoint: tiny-a 5.5e-2, measured 2.5e-2 after layer 0 growing to
//! 4.0e-2 at the last layer and 4.3e-2 normed; tiny-b 2.6e-2, measured 1.6e-2 to 2.0e-2. 1.3×.

mod common;

use common::{assert_err_over_rms, config_name, each, f32s, fixture, grids, i64s, F32_BOUND};
use std::sync::Arc;
use worldtokens_engine::DType;
use worldtokens_loader::{Checkpoint, Qwen3VlConfig, Tokenizer};
use worldtokens_models::qwen3vl::{positions, prompt, Text, Vision, VisionFeatures};

#[test]
fn qwen3vl_forward_matches_transformers() {
    each(|e| {
        for name in ["tiny-a", "tiny-b"] {
            let dir = fixture(&format!("qwen3vl/{name}"));
            let cfg = Qwen3VlConfig::open(&dir).unwrap();
            let ck = Arc::new(Checkpoint::open(&dir).unwrap());
            let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
            let want = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let grids = grids(&want);
            let ids: Vec<u32> = i64s(&want.tensor("input_ids").unwrap()).iter().map(|&v| v as u32).collect();
            // The prompt built by the engine from the instruction equals the reference's ids.
            let tok = Tokenizer::open(&dir).unwrap();
            let prompt = prompt::build(&tok, &cfg, &grids, "put the black bowl on the plate").unwrap();
            assert_eq!(prompt.input_ids, ids, "{name}: prompt ids");
            let pos = positions::position_ids(&ids, cfg.image_token_id, &grids, cfg.vision.spatial_merge_size).unwrap();
            let want_pos = i64s(&want.tensor("position_ids").unwrap());
            assert_eq!(pos.concat(), want_pos, "{name}: position ids");
            let image_slots: Vec<usize> =
                ids.iter().enumerate().filter(|(_, &t)| t == cfg.image_token_id).map(|(i, _)| i).collect();

            let bf16_bound = if name == "tiny-a" { 5.5e-2 } else { 2.6e-2 };
            for (dtype, bound) in [(DType::F32, F32_BOUND), (DType::BF16, bf16_bound)] {
                let tag = format!("{name} {} [{}]", dtype.name(), config_name(e));
                let vision = Vision::load(e, &ck, &cfg.vision, dtype).unwrap();
                let text = Text::load(e, ck.clone(), &cfg.text, dtype).unwrap();
                let mut rec = e.recorder();
                let vio = vision.record(&mut rec, &grids).unwrap();
                let feats = VisionFeatures {
                    image_embeds: &vio.image_embeds,
                    deepstack: &vio.deepstack,
                    positions: &image_slots,
                };
                let tio = text.record(&mut rec, ids.len(), Some(feats), true, None).unwrap();
                let outs: Vec<usize> = tio.layers.iter().map(|t| rec.output(t).unwrap()).collect();
                let normed = rec.output(&tio.hidden_normed).unwrap();
                let prenorm = rec.output(&tio.hidden_prenorm).unwrap();
                let graph = rec.finish().unwrap();

                e.write(&vio.pixel_values, &f32s(&want.tensor("pixel_values").unwrap())).unwrap();
                e.write(&tio.embeds, &text.embed(&ids).unwrap()).unwrap();
                let (cos, sin) = positions::mrope_tables(&pos, &cfg.text);
                e.write(&tio.rope_cos, &cos).unwrap();
                e.write(&tio.rope_sin, &sin).unwrap();
                let report = graph.run().unwrap();

                let layers = cfg.text.num_hidden_layers;
                for (k, o) in outs.iter().enumerate() {
                    let want_k = f32s(&want.tensor(&format!("hidden.{k}")).unwrap());
                    assert_err_over_rms(&format!("{tag} hidden.{k}"), &report.outputs[*o], &want_k, bound);
                }
                let want_last = f32s(&want.tensor(&format!("hidden.{layers}")).unwrap());
                assert_err_over_rms(&format!("{tag} prenorm"), &report.outputs[prenorm], &want_last, bound);
                let want_normed = f32s(&want.tensor("hidden_normed").unwrap());
                assert_err_over_rms(&format!("{tag} hidden_normed"), &report.outputs[normed], &want_normed, bound);

                // Truncated after layer 0: the output is hidden_states[1] (DeepStack included).
                let mut rec = e.recorder();
                let vio = vision.record(&mut rec, &grids).unwrap();
                let feats = VisionFeatures {
                    image_embeds: &vio.image_embeds,
                    deepstack: &vio.deepstack,
                    positions: &image_slots,
                };
                let tio = text.record(&mut rec, ids.len(), Some(feats), false, Some(0)).unwrap();
                let o = rec.output(&tio.hidden_prenorm).unwrap();
                let graph = rec.finish().unwrap();
                e.write(&vio.pixel_values, &f32s(&want.tensor("pixel_values").unwrap())).unwrap();
                e.write(&tio.embeds, &text.embed(&ids).unwrap()).unwrap();
                e.write(&tio.rope_cos, &cos).unwrap();
                e.write(&tio.rope_sin, &sin).unwrap();
                let want_1 = f32s(&want.tensor("hidden.1").unwrap());
                assert_err_over_rms(
                    &format!("{tag} truncated after layer 0"),
                    &graph.run().unwrap().outputs[o],
                    &want_1,
                    bound,
                );
                assert!(text.record(&mut e.recorder(), ids.len(), None, false, Some(layers)).is_err());
            }
        }
    });
}
