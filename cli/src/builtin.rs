//! The built-in default policy and sample camera views, so `act` and `bench` run on a fresh
//! machine with no weights: the `small` random-weight preset, synthesized once into the cache
//! folder (`models::presets::cache_dir`), and the two sample photos bundled with the presets.

use crate::progress::{Progress, Unit};
use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::presets::{cache_dir, cached_package, preset};
pub use worldtokens_models::presets::{sample_views, SAMPLE_INSTRUCTION as INSTRUCTION};

/// The package of a preset (random weights, seed 0, bf16), synthesized on first use with a
/// progress bar.
pub fn preset_package(name: &str) -> Result<PathBuf, String> {
    let p = preset(name).map_err(|e| e.to_string())?;
    let dir = cache_dir().join(format!("preset-{name}-seed0-bf16-v1"));
    if !dir.join("policy.safetensors").is_file() {
        eprintln!("synthesizing the `{name}` preset (random weights) into {} — once", dir.display());
    }
    let total = worldtokens_models::presets::package_bytes(&p, StoreDtype::BF16).map_err(|e| e.to_string())?;
    let mut bar = Progress::new("synth", total, Unit::Bytes);
    cached_package(name, &mut |d, _| bar.set(d)).map_err(|e| e.to_string())
}
