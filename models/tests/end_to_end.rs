//! The whole World Tokens pipeline in one graph and one submit — camera-view files and an
//! instruction in, actions out — against the references chained the same way (transformers 4.57.0
//! for tiny-a's Qwen3-VL, then the PyTorch adapter and head of tests/fixtures/reference_policy.py):
//! preprocessing → prompt → vision tower → language model (last_prenorm) → World Adapter → 4 Euler
//! steps of the DiT with a state token. Bound: `F32_BOUND` on max error / RMS of the reference for
//! the world tokens and the actions (f32 weights; measured 2.9e-6 and 1.6e-6). Run in every
//! configuration, the unchecked shader path of release builds included.

mod common;

use common::{adapter_a, assert_err_over_rms, config_name, each, f32s, fixture, head_a, F32_BOUND};
use std::sync::Arc;
use worldtokens_engine::DType;
use worldtokens_loader::{Checkpoint, PreprocessConfig, Qwen3VlConfig, Rgb8, Tokenizer};
use worldtokens_models::action_expert::{ActionExpert, FlowOptions};
use worldtokens_models::qwen3vl::{positions, prompt, Text, Vision, VisionFeatures};
use worldtokens_models::world_adapter::WorldAdapter;

#[test]
fn images_and_instruction_to_actions() {
    each(|e| {
        let vlm_dir = fixture("qwen3vl/tiny-a");
        let cfg = Qwen3VlConfig::open(&vlm_dir).unwrap();
        let pre = PreprocessConfig::open(&vlm_dir).unwrap();
        let tok = Tokenizer::open(&vlm_dir).unwrap();
        let ck = Arc::new(Checkpoint::open(&vlm_dir).unwrap());
        let (mut pixels, mut grids) = (Vec::new(), Vec::new());
        for v in ["view0.png", "view1.png"] {
            let p = pre.patches(&Rgb8::open(&vlm_dir.join(v)).unwrap()).unwrap();
            pixels.extend(p.values);
            grids.push(p.grid_thw);
        }
        let prompt = prompt::build(&tok, &cfg, &grids, "put the black bowl on the plate").unwrap();
        let pos = positions::position_ids(&prompt.input_ids, cfg.image_token_id, &grids, 2).unwrap();

        let adapter_ck =
            std::sync::Arc::new(Checkpoint::open(&fixture("policy/adapter-a/policy.safetensors")).unwrap());
        let head_ck = std::sync::Arc::new(Checkpoint::open(&fixture("policy/head-a/policy.safetensors")).unwrap());
        let sizes = adapter_a();
        let head_sizes = head_a();
        let vision = Vision::load(e, &ck, &cfg.vision, DType::F32).unwrap();
        let text = Text::load(e, ck.clone(), &cfg.text, DType::F32).unwrap();
        let adapter = WorldAdapter::load(e, &adapter_ck, &sizes, cfg.text.hidden_size, DType::F32).unwrap();
        let head = ActionExpert::load(e, &head_ck, &head_sizes, sizes.hidden_size, DType::F32).unwrap();

        let mut rec = e.recorder();
        let vio = vision.record(&mut rec, &grids).unwrap();
        let feats = VisionFeatures {
            image_embeds: &vio.image_embeds,
            deepstack: &vio.deepstack,
            positions: &prompt.image_positions,
        };
        let tio = text.record(&mut rec, prompt.input_ids.len(), Some(feats), false, None).unwrap();
        let aio = adapter.record(&mut rec, &tio.hidden_prenorm, None).unwrap();
        let flow = FlowOptions {
            steps: head_sizes.num_inference_steps,
            with_state: true,
            cache_conditioning: true,
            encoder_mask: None,
            batch: 1,
            guidance: false,
        };
        let fio = head.record(&mut rec, &aio.world_tokens, &flow).unwrap();
        let (o_w, o_a) = (rec.output(&aio.world_tokens).unwrap(), rec.output(&fio.actions).unwrap());
        let graph = rec.finish().unwrap();

        let want_bytes = std::fs::read(fixture("policy/end-to-end/expected.safetensors")).unwrap();
        let want = safetensors::SafeTensors::deserialize(&want_bytes).unwrap();
        e.write(&vio.pixel_values, &pixels).unwrap();
        e.write(&tio.embeds, &text.embed(&prompt.input_ids).unwrap()).unwrap();
        let (cos, sin) = positions::mrope_tables(&pos, &cfg.text);
        e.write(&tio.rope_cos, &cos).unwrap();
        e.write(&tio.rope_sin, &sin).unwrap();
        e.write(&fio.noise, &f32s(&want.tensor("noise").unwrap())).unwrap();
        e.write(fio.state.as_ref().unwrap(), &f32s(&want.tensor("state").unwrap())).unwrap();
        let r = graph.run().unwrap();
        let what = |t: &str| format!("end to end [{}] {t}", config_name(e));
        let want_w = f32s(&want.tensor("world_tokens").unwrap());
        assert_err_over_rms(&what("world tokens"), &r.outputs[o_w], &want_w, F32_BOUND);
        assert_err_over_rms(&what("actions"), &r.outputs[o_a], &f32s(&want.tensor("actions").unwrap()), F32_BOUND);
        // The regions are timed where the adapter has timestamps (on lavapipe: the features and
        // unchecked configurations), and absent otherwise (the fallback).
        let names: Vec<&str> = r.gpu_ms.iter().map(|(n, _)| n.as_str()).collect();
        if e.caps.timestamps {
            assert_eq!(names, ["vision", "text", "adapter", "head"]);
            assert!(r.gpu_ms.iter().all(|(_, ms)| ms.is_finite() && *ms > 0.0), "{:?}", r.gpu_ms);
        } else {
            assert!(names.is_empty(), "timed regions without timestamps: {names:?}");
        }
    });
}
