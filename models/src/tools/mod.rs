//! What is built around the models rather than being one: random-weight presets and checkpoints
//! (`worldtokens synth`, the built-in policy, tests, benchmarks), the checkpoint converter
//! (`worldtokens convert`) and the policy's kernel shapes at the paper's geometry (benchmarks).
//! The model core (`layers`, `qwen3vl`, `world_adapter`, `action_expert`, `policy`) never uses
//! them.

pub mod convert;
pub mod presets;
pub mod shapes;
pub mod synth;
