//! The cache folder: the built-in policy is synthesized into it once, and the engine keeps its
//! measured kernel choices there (`DeviceOptions::tuning_cache`). Every front end uses these two
//! functions, so the folder and the preset's name within it are written only here.

use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::tools::presets::{preset, synth_package};
use worldtokens_models::{ModelError, Result};

/// An environment variable's value, with an empty one treated as unset (as XDG says for its
/// variables; an empty `WORLDTOKENS_CACHE` would otherwise mean the current directory).
fn var(name: &str) -> Option<std::ffi::OsString> {
    std::env::var_os(name).filter(|v| !v.is_empty())
}

/// `WORLDTOKENS_CACHE`, else `$XDG_CACHE_HOME/worldtokens`, else `~/.cache/worldtokens`.
pub fn folder() -> PathBuf {
    if let Some(d) = var("WORLDTOKENS_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = var("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("worldtokens");
    }
    match var("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("worldtokens"),
        None => std::env::temp_dir().join("worldtokens-cache"),
    }
}

/// Where a preset's package lives in the cache folder (random weights, seed 0, bf16; `v1` is the
/// layout's version, bumped when a preset's weights change).
pub fn preset_folder(name: &str) -> PathBuf {
    folder().join(format!("preset-{name}-seed0-bf16-v1"))
}

/// Whether the preset's package is already in the cache folder.
pub fn has_preset(name: &str) -> bool {
    preset_folder(name).join("policy.safetensors").is_file()
}

/// The package of a preset, synthesized on first use; `progress(done, total)` in bytes while it
/// is written.
pub fn preset_package(name: &str, progress: &mut dyn FnMut(usize, usize)) -> Result<PathBuf> {
    let p = preset(name)?;
    let dir = preset_folder(name);
    if has_preset(name) {
        return Ok(dir);
    }
    let root = folder();
    std::fs::create_dir_all(&root).map_err(|e| ModelError::Input(format!("cannot create {}: {e}", root.display())))?;
    match synth_package(&p, &dir, 0, StoreDtype::BF16, progress) {
        Ok(()) => Ok(dir),
        // Another process synthesized it meanwhile: use theirs.
        Err(_) if has_preset(name) => Ok(dir),
        Err(e) => Err(e),
    }
}
