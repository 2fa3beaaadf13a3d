//! The built-in default policy and sample camera views, so `act` and `bench` run on a fresh
//! machine with no weights: the `small` random-weight preset, synthesized once into the cache
//! folder (`WORLDTOKENS_CACHE`, else `$XDG_CACHE_HOME/worldtokens`, else `~/.cache/worldtokens`),
//! and the two sample photos bundled with the presets.

use crate::progress::{Progress, Unit};
use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::presets::{preset, synth_package};
pub use worldtokens_models::presets::{sample_views, SAMPLE_INSTRUCTION as INSTRUCTION};

pub fn cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("WORLDTOKENS_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("worldtokens");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("worldtokens"),
        None => std::env::temp_dir().join("worldtokens-cache"),
    }
}

/// The package of a preset (random weights, seed 0, bf16), synthesized on first use.
pub fn preset_package(name: &str) -> Result<PathBuf, String> {
    let p = preset(name).map_err(|e| e.to_string())?;
    let dir = cache_dir().join(format!("preset-{name}-seed0-bf16-v1"));
    if dir.join("policy.safetensors").is_file() {
        return Ok(dir);
    }
    std::fs::create_dir_all(cache_dir()).map_err(|e| format!("cannot create {}: {e}", cache_dir().display()))?;
    eprintln!("synthesizing the `{name}` preset (random weights) into {} — once", dir.display());
    let total = worldtokens_models::presets::package_bytes(&p, StoreDtype::BF16).map_err(|e| e.to_string())?;
    let mut bar = Progress::new("synth", total, Unit::Bytes);
    match synth_package(&p, &dir, 0, StoreDtype::BF16, &mut |d, _| bar.set(d)) {
        Ok(()) => Ok(dir),
        // Another process synthesized it meanwhile: use theirs.
        Err(_) if dir.join("policy.safetensors").is_file() => Ok(dir),
        Err(e) => Err(e.to_string()),
    }
}
