//! The whole World Tokens pipeline in one graph and one submit — camera-view files and an
//! instruction in, actions out — against the references chained the same way (transformers 4.57.0
//! for tiny-a's Qwen3-VL, then the PyTorch adapter and head of tests/fixtures/reference_policy.py):
//! preprocessing → prompt → vision tower → language model (last_prenorm) → World Adapter → 4 Euler
//! steps of the DiT with a state token. Bound: 1e-4 relative on the world tokens and the actions
//! (f32 weights).

mod common;

use common::{engine, f32s, fixture, head_a, rel_err};
use std::sync::Arc;
use worldtokens_engine::DType;
use worldtokens_loader::policy::AdapterSizes;
use worldtokens_loader::{Checkpoint, PreprocessConfig, Qwen3VlConfig, Rgb8, Tokenizer};
use worldtokens_models::action_expert::{ActionExpert, FlowOptions};
use worldtokens_models::qwen3vl::{positions, prompt, Text, Vision, VisionFeatures};
use worldtokens_models::world_adapter::WorldAdapter;

#[test]
fn images_and_instruction_to_actions() {
    let e = engine();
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

    let adapter_ck = std::sync::Arc::new(Checkpoint::open(&fixture("policy/adapter-a/policy.safetensors")).unwrap());
    let head_ck = std::sync::Arc::new(Checkpoint::open(&fixture("policy/head-a/policy.safetensors")).unwrap());
    let sizes =
        AdapterSizes { num_queries: 12, num_layers: 2, hidden_size: 48, num_heads: 4, ffn_size: 56, norm_eps: 1e-5 };
    let head_sizes = head_a();
    let vision = Vision::load(&e, &ck, &cfg.vision, DType::F32).unwrap();
    let text = Text::load(&e, ck.clone(), &cfg.text, DType::F32).unwrap();
    let adapter = WorldAdapter::load(&e, &adapter_ck, &sizes, cfg.text.hidden_size, DType::F32).unwrap();
    let head = ActionExpert::load(&e, &head_ck, &head_sizes, sizes.hidden_size, DType::F32).unwrap();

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
    let w_err = rel_err(&r.outputs[o_w], &f32s(&want.tensor("world_tokens").unwrap()));
    let a_err = rel_err(&r.outputs[o_a], &f32s(&want.tensor("actions").unwrap()));
    eprintln!("world tokens: relative error {w_err:.2e}; actions: {a_err:.2e}");
    assert!(w_err <= 1e-4 && a_err <= 1e-4, "world tokens {w_err:e}, actions {a_err:e}");
    let names: Vec<&str> = r.gpu_ms.iter().map(|(n, _)| n.as_str()).collect();
    if e.caps.timestamps {
        assert_eq!(names, ["vision", "text", "adapter", "head"]);
    }
}
