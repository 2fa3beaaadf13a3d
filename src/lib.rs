//! worldtokens: World Tokens robot policies on WebGPU. This facade re-exports the crates:
//! `engine` (GPU runtime and WGSL kernels), `loader` (checkpoints, configs, tokenizer, images),
//! `models` (Qwen3-VL, the World Adapter, the action expert and the `Policy` API) and `runtime`
//! (requests, sessions with their compiled steps, the shared device thread, the cache folder).

pub use worldtokens_engine as engine;
pub use worldtokens_loader as loader;
pub use worldtokens_models as models;
pub use worldtokens_runtime as runtime;
