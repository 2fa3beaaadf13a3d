//! worldtokens-models: the policy's networks described as engine graphs. Each model loads its
//! weights through a prefix-scoped checkpoint view and records its computation into a `Recorder`;
//! the engine owns compilation, caching and scheduling.

pub mod action_expert;
pub mod convert;
pub mod error;
pub mod policy;
pub mod presets;
pub mod qwen3vl;
pub mod shapes;
pub mod synth;
mod weights;
pub mod world_adapter;

pub use error::{ModelError, Result};
