//! The World Adapter against the PyTorch reference written from docs/REFERENCE.md §7
//! (tests/fixtures/reference_policy.py): two configurations, one with a padded context. Error:
//! max |engine − reference| / RMS of the reference (`err_over_rms`); bounds: f32 `F32_BOUND`; bf16
//! 1.7e-2, measured 1.27e-2 (adapter-a) and 1.10e-2 (adapter-b), the same in every configuration:
//! the error is the weights' bf16 rounding (the reference keeps f32 weights), so it does not vary
//! with the adapter, and the bound leaves 1.3×.

mod common;

use common::{adapter_a, assert_err_over_rms, config_name, each, f32s, fixture, F32_BOUND};
use worldtokens_engine::DType;
use worldtokens_loader::policy::AdapterSizes;
use worldtokens_loader::Checkpoint;
use worldtokens_models::world_adapter::WorldAdapter;

#[test]
fn world_adapter_matches_reference() {
    each(|e| {
        let cases = [
            ("adapter-a", adapter_a(), 80),
            (
                "adapter-b",
                AdapterSizes {
                    num_queries: 7,
                    num_layers: 3,
                    hidden_size: 64,
                    num_heads: 4,
                    ffn_size: 64,
                    norm_eps: 1e-6,
                },
                64,
            ),
        ];
        for (name, cfg, context_size) in cases {
            let dir = fixture(&format!("policy/{name}"));
            let ck = std::sync::Arc::new(Checkpoint::open(&dir.join("policy.safetensors")).unwrap());
            let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
            let want = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            let h = f32s(&want.tensor("context").unwrap());
            let mask: Vec<u32> = want
                .tensor("key_mask")
                .unwrap()
                .data()
                .chunks(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as u32)
                .collect();
            let w_ref = f32s(&want.tensor("world_tokens").unwrap());
            for (dtype, bound) in [(DType::F32, F32_BOUND), (DType::BF16, 1.7e-2)] {
                let adapter = WorldAdapter::load(e, &ck, &cfg, context_size, dtype).unwrap();
                let ctx = e.upload("context", &[mask.len(), context_size], &h).unwrap();
                let km = e.upload_u32("key mask", &mask).unwrap();
                let mut rec = e.recorder();
                let io = adapter.record(&mut rec, &ctx, Some(&km)).unwrap();
                let o = rec.output(&io.world_tokens).unwrap();
                let got = rec.finish().unwrap().run().unwrap().outputs[o].clone();
                let what = format!("{name} {} [{}] world tokens", dtype.name(), config_name(e));
                assert_err_over_rms(&what, &got, &w_ref, bound);
            }
        }
    });
}
