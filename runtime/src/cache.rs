//! The cache folder: the built-in policy is synthesized into it once, and the engine keeps its
//! measured kernel choices there (`DeviceOptions::tuning_cache`). Every front end uses these two
//! functions, so the folder and the preset's name within it are written only here.

use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::tools::presets::{partial_prefix, preset, synth_package};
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
    // One synthesis at a time in this process, so a temp folder with this process's id is never
    // one of ours in progress (see `clear_abandoned`).
    static SYNTHESIZING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = SYNTHESIZING.lock().unwrap_or_else(|p| p.into_inner());
    if has_preset(name) {
        return Ok(dir);
    }
    let root = folder();
    std::fs::create_dir_all(&root).map_err(|e| ModelError::Input(format!("cannot create {}: {e}", root.display())))?;
    clear_abandoned(&dir);
    match synth_package(&p, &dir, 0, StoreDtype::BF16, progress) {
        Ok(()) => Ok(dir),
        // Another process synthesized it meanwhile: use theirs.
        Err(_) if has_preset(name) => Ok(dir),
        Err(e) => Err(e),
    }
}

/// Remove the temp folders of runs that were interrupted while synthesizing `dir`: their process
/// is gone, or has this process's id (a container's restart repeats ids) while this process
/// synthesizes nothing else (the lock in `preset_package`). Where
/// processes cannot be looked up (no `/proc`), nothing is removed: the folders only take space,
/// as each run writes a folder of its own.
fn clear_abandoned(dir: &std::path::Path) {
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name()) else { return };
    if !std::path::Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    let prefix = partial_prefix(name);
    for e in entries.flatten() {
        let file = e.file_name();
        let Some(rest) = file.to_str().and_then(|f| f.strip_prefix(&prefix)) else { continue };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
        let alive = pid != std::process::id() && std::path::Path::new(&format!("/proc/{pid}")).exists();
        if !alive {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}
