//! The built-in default policy and sample camera views, so `act` and `bench` run on a fresh
//! machine with no weights: the `small` random-weight preset, synthesized once into the cache
//! folder (`worldtokens_runtime::cache`), and the two sample photos bundled with the presets.

use crate::progress::{Progress, Unit};
use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::tools::presets::{package_bytes, preset};
pub use worldtokens_models::tools::presets::{sample_views, SAMPLE_INSTRUCTION as INSTRUCTION};
use worldtokens_runtime::cache;

/// The package of a preset (random weights, seed 0, bf16), synthesized on first use with a
/// progress bar.
pub fn preset_package(name: &str) -> Result<PathBuf, String> {
    let p = preset(name).map_err(|e| e.to_string())?;
    if !cache::has_preset(name) {
        let dir = cache::preset_folder(name);
        eprintln!("synthesizing the `{name}` preset (random weights) into {} — once", dir.display());
    }
    let total = package_bytes(&p, StoreDtype::BF16).map_err(|e| e.to_string())?;
    let mut bar = Progress::new("synth", total, Unit::Bytes);
    cache::preset_package(name, &mut |d, _| bar.set(d)).map_err(|e| e.to_string())
}
