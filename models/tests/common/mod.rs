//! Shared by the model tests: fixture paths, tensor decoding; from the test-support crate the
//! engines (every test runs in each configuration: optional features on, forced off, and the
//! unchecked shader path of release builds) and the error measure.
#![allow(dead_code)]

#[allow(unused_imports)]
pub use worldtokens_test_support::compare::{assert_allclose, assert_err_over_rms, err_over_rms, F32_BOUND};
#[allow(unused_imports)]
pub use worldtokens_test_support::engines::{config_name, each, each_private, engine, Setup};
#[allow(unused_imports)]
pub use worldtokens_test_support::{fixture, package};

use worldtokens_loader::policy::{AdapterSizes, HeadSizes};

/// tiny-a's two camera views (real photos) and their (W, H) sizes.
pub fn tiny_a_views() -> (Vec<worldtokens_loader::Rgb8>, Vec<(usize, usize)>) {
    let dir = fixture("qwen3vl/tiny-a");
    let views: Vec<_> =
        ["view0.png", "view1.png"].iter().map(|v| worldtokens_loader::Rgb8::open(&dir.join(v)).unwrap()).collect();
    let sizes = views.iter().map(|v| (v.width, v.height)).collect();
    (views, sizes)
}

pub fn f32s(t: &safetensors::tensor::TensorView) -> Vec<f32> {
    t.data().chunks(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

pub fn i64s(t: &safetensors::tensor::TensorView) -> Vec<i64> {
    t.data().chunks(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect()
}

/// The (t, h, w) image grids stored as `image_grid_thw` in a fixture.
pub fn grids(want: &safetensors::SafeTensors) -> Vec<[usize; 3]> {
    i64s(&want.tensor("image_grid_thw").unwrap())
        .chunks(3)
        .map(|g| [g[0] as usize, g[1] as usize, g[2] as usize])
        .collect()
}

/// The adapter-a fixture's sizes (12 queries over an 80-wide context).
pub fn adapter_a() -> AdapterSizes {
    AdapterSizes { num_queries: 12, num_layers: 2, hidden_size: 48, num_heads: 4, ffn_size: 56, norm_eps: 1e-5 }
}

/// The head-a fixture's sizes (interleaved, with a state).
pub fn head_a() -> HeadSizes {
    HeadSizes {
        hidden_size: 48,
        num_heads: 4,
        num_layers: 4,
        ffn_size: 192,
        output_dim: 40,
        mlp_hidden_size: 56,
        interleave_self_attention: true,
        num_future_tokens: 6,
        max_seq_len: 32,
        action_dim: 7,
        state_dim: 5,
        action_horizon: 8,
        num_timestep_buckets: 1000,
        num_inference_steps: 4,
    }
}

/// The head-b fixture's sizes (the legacy all-cross variant, no state, 3 steps).
pub fn head_b() -> HeadSizes {
    HeadSizes {
        hidden_size: 32,
        num_heads: 2,
        num_layers: 3,
        ffn_size: 128,
        output_dim: 24,
        mlp_hidden_size: 40,
        state_dim: 0,
        num_future_tokens: 4,
        max_seq_len: 16,
        interleave_self_attention: false,
        num_inference_steps: 3,
        ..head_a()
    }
}
