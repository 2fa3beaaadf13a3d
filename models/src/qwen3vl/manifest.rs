//! Every tensor a Qwen3-VL checkpoint holds for the policy, with its shape and placement, declared
//! by the models' own constructors (docs/REFERENCE.md §11.1): what loading expects, what
//! synthesis writes, what conversion keeps.

use super::{Text, Vision};
use crate::error::Result;
use crate::layers::{Manifest, Spec, WeightSpec, Weights};
use worldtokens_loader::Qwen3VlConfig;

/// Every tensor the engine reads, vision tower first (`lm_head.weight` is not among them).
pub fn manifest(cfg: &Qwen3VlConfig) -> Result<Vec<WeightSpec>> {
    Manifest::collect(|m| {
        Vision::<Spec>::new(&m.pp("model.visual"), &cfg.vision)?;
        Text::<Spec>::new(&m.pp("model.language_model"), &cfg.text)
    })
}
