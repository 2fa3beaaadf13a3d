//! worldtokens-models: the policy's networks described as engine graphs. Each model is composed
//! of the building blocks in `layers`, built from a prefix-scoped weight source (which loads the
//! weights, or only declares them for the manifest), and records its computation into a
//! `Recorder`; the engine owns compilation, caching and scheduling.

pub mod action_expert;
pub mod convert;
pub mod error;
pub mod layers;
pub mod policy;
pub mod presets;
pub mod qwen3vl;
pub mod shapes;
pub mod synth;
pub mod world_adapter;

pub use error::{ModelError, Result};
