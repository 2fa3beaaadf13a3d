//! Opening and closing a policy, and what it is: `wt_policy_open`, `wt_policy_close`,
//! `wt_policy_info` and the string getters.

use crate::boundary::{c_string, guard, optional_text, required, slice, wt_error, wt_status, Failure};
use std::ffi::{c_char, CString};
use std::path::PathBuf;
use std::sync::Mutex;
use worldtokens_engine::{DType, DeviceOptions};
use worldtokens_loader::limits;
use worldtokens_runtime::{cache, Options, Runner};

/// The width and height of one camera's views, in pixels.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct wt_view_size {
    pub width: u32,
    pub height: u32,
}

/// How to open a policy. All zeros (`wt_open_options o = {0};`) is the default: the first
/// adapter found, the package's dtype, seed 0, 64-token instructions, steps compiled on first use.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct wt_open_options {
    /// A case-insensitive substring of the adapter's name, or NULL for the default adapter
    /// (`WGPU_ADAPTER_NAME` when set).
    pub adapter: *const c_char,
    /// Pick a software (CPU) adapter such as lavapipe.
    pub software: bool,
    /// Storage dtype of the weight matrices on the GPU: "bf16", "f16" or "f32", or "int8" /
    /// "int4" (groups of 128; "int4-g64", "int4-g32") to quantize them while loading; NULL: the
    /// converted file's, else bf16. A quantized file keeps its own format.
    pub dtype: *const c_char,
    /// Seed of the noise stream for steps that give neither noise nor a seed.
    pub seed: u64,
    /// The longest instruction, in tokens, a step accepts (0: 64; at most 8192).
    pub max_instruction_tokens: u32,
    /// Compile the step for these view sizes, one per camera in the policy's camera order, before
    /// `wt_policy_open` returns, so the first step does not compile (a controller's first control
    /// period). NULL with `view_count` 0: compile on first use.
    pub view_sizes: *const wt_view_size,
    pub view_count: usize,
}

/// What a policy is. Strings are read with the getters (`wt_policy_camera`, …).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct wt_info {
    /// Actions per chunk (H).
    pub action_horizon: usize,
    /// Values per action (A): a step writes H × A floats, row by row.
    pub action_dim: usize,
    /// Values of the robot state a step takes; 0 when the policy has no state encoder.
    pub state_dim: usize,
    /// Cameras, i.e. views per step, in the order `wt_policy_camera` names them.
    pub camera_count: usize,
    /// The policy's own resize of every view, or 0 × 0 when it keeps the views' sizes.
    pub image_width: usize,
    pub image_height: usize,
    /// The longest instruction, in tokens, a step accepts.
    pub max_instruction_tokens: usize,
    /// Datasets of the statistics file (the possible `unnorm_key`s; `wt_policy_dataset`).
    pub dataset_count: usize,
    /// The package says its weights are random (a synthesized test policy): its actions mean nothing.
    pub random_weights: bool,
}

/// A policy loaded and running on its device (an opaque handle).
pub struct wt_policy {
    pub(crate) runner: Runner,
    /// The timings of the last step that finished on this handle (name, milliseconds).
    pub(crate) last_timing: Mutex<Option<Vec<(CString, f64)>>>,
    cameras: Vec<CString>,
    datasets: Vec<CString>,
    architecture: CString,
    adapter: CString,
}

/// Open a policy package (a folder or a converted `.wt.safetensors` file), or the built-in
/// `small` random-weight policy when `path` is NULL (synthesized once into the cache folder).
/// `options` NULL means all defaults. On success `*policy` is the new handle, to be closed with
/// `wt_policy_close`.
///
/// # Safety
/// `path` and the strings in `options` are NULL or NUL-terminated; `options` is NULL or valid,
/// with `view_sizes` pointing to `view_count` entries; `policy` points to writable storage;
/// `error` is NULL or points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_open(
    path: *const c_char,
    options: *const wt_open_options,
    policy: *mut *mut wt_policy,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        if policy.is_null() {
            return Err(Failure::null("policy (where the new handle goes)"));
        }
        let defaults = wt_open_options {
            adapter: std::ptr::null(),
            software: false,
            dtype: std::ptr::null(),
            seed: 0,
            max_instruction_tokens: 0,
            view_sizes: std::ptr::null(),
            view_count: 0,
        };
        let o = unsafe { options.as_ref() }.copied().unwrap_or(defaults);
        let path = unsafe { optional_text(path, "path") }?;
        let adapter = unsafe { optional_text(o.adapter, "options.adapter") }?;
        let dtype = unsafe { optional_text(o.dtype, "options.dtype") }?;
        let sizes = unsafe { slice(o.view_sizes, o.view_count, "options.view_sizes") }?;
        if let Some(d) = dtype {
            DType::parse(d).map_err(|_| {
                Failure::argument(format!("options.dtype is `{d}`; use bf16, f16, f32, int8 or int4[-g32|-g64|-g128]"))
            })?;
        }
        let tokens = match o.max_instruction_tokens as usize {
            0 => 64,
            n if n > limits::MAX_INSTRUCTION_TOKENS => {
                return Err(Failure::argument(format!(
                    "options.max_instruction_tokens is {n}; at most {} are supported",
                    limits::MAX_INSTRUCTION_TOKENS
                )))
            }
            n => n,
        };
        let model = match path {
            Some(p) => PathBuf::from(p),
            None => cache::preset_package("small", &mut |_, _| {}).map_err(worldtokens_runtime::Error::from)?,
        };
        // Kernel choices cached where the CLI and Python cache them (`worldtokens tune` fills it).
        let device = DeviceOptions {
            adapter_name: adapter.map(str::to_string),
            software: o.software,
            tuning_cache: Some(cache::folder()),
            ..Default::default()
        };
        let runner = Runner::start(Options {
            dtype: dtype.map(str::to_string),
            seed: o.seed,
            max_instruction_tokens: tokens,
            ..Options::new(device, model)
        })?;
        if !sizes.is_empty() {
            prepare(&runner, sizes)?;
        }
        let m = &runner.metadata;
        let handle = wt_policy {
            cameras: m.cameras.iter().map(|c| c_string(c)).collect(),
            datasets: m.datasets.iter().map(|d| c_string(d)).collect(),
            architecture: c_string(m.architecture),
            adapter: c_string(&m.adapter),
            last_timing: Mutex::new(None),
            runner,
        };
        unsafe { *policy = Box::into_raw(Box::new(handle)) };
        Ok(())
    })
}

/// Compile the step for views of these sizes (one per camera, in the policy's camera order) now,
/// rather than in the first step that brings them: what `wt_open_options.view_sizes` does, for a
/// caller that learns its cameras' sizes after opening. A no-op when already compiled.
///
/// # Safety
/// `policy` is NULL or an open handle; `view_sizes` is NULL or points to `view_count` entries;
/// `error` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_prepare(
    policy: *mut wt_policy,
    view_sizes: *const wt_view_size,
    view_count: usize,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        let p = unsafe { required(policy.cast_const(), "policy") }?;
        let sizes = unsafe { slice(view_sizes, view_count, "view_sizes") }?;
        prepare(&p.runner, sizes)
    })
}

/// Compile the step for these sizes, with a state token when the policy has a state encoder.
fn prepare(runner: &Runner, sizes: &[wt_view_size]) -> Result<(), Failure> {
    let sizes = sizes.iter().map(|s| (s.width as usize, s.height as usize)).collect();
    Ok(runner.prepare(sizes, runner.metadata.state_dim > 0)?)
}

/// Close a policy: wait for its queued steps, stop its device thread, free it. NULL does nothing.
///
/// # Safety
/// `policy` is NULL or an open handle; no other call on it runs or follows.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_close(policy: *mut wt_policy) {
    if !policy.is_null() {
        // Joins the device thread, so nothing of the policy runs after the call returns; a panic
        // there must not unwind into C.
        let _ =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe { Box::from_raw(policy) }.runner.close()));
    }
}

/// What the policy is (the chunk's shape, the state, the cameras).
///
/// # Safety
/// `policy` is NULL or an open handle; `info` is NULL or writable; `error` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_info(
    policy: *const wt_policy,
    info: *mut wt_info,
    error: *mut *mut wt_error,
) -> wt_status {
    guard(error, || {
        let p = unsafe { required(policy, "policy") }?;
        if info.is_null() {
            return Err(Failure::null("info"));
        }
        let m = &p.runner.metadata;
        let [image_width, image_height] = m.image_size.unwrap_or([0, 0]);
        let out = wt_info {
            action_horizon: m.action_horizon,
            action_dim: m.action_dim,
            state_dim: m.state_dim,
            camera_count: m.cameras.len(),
            image_width,
            image_height,
            max_instruction_tokens: m.max_instruction_tokens,
            dataset_count: m.datasets.len(),
            random_weights: m.random_weights,
        };
        unsafe { *info = out };
        Ok(())
    })
}

/// The name of camera `index` (in the order a step gives its views), or NULL when `index` is out
/// of range. The string lives as long as the handle.
///
/// # Safety
/// `policy` is NULL or an open handle.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_camera(policy: *const wt_policy, index: usize) -> *const c_char {
    let p = unsafe { policy.as_ref() };
    p.and_then(|p| p.cameras.get(index)).map_or(std::ptr::null(), |c| c.as_ptr())
}

/// The name of dataset `index` of the statistics file (an `unnorm_key`), or NULL when out of range.
///
/// # Safety
/// `policy` is NULL or an open handle.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_dataset(policy: *const wt_policy, index: usize) -> *const c_char {
    let p = unsafe { policy.as_ref() };
    p.and_then(|p| p.datasets.get(index)).map_or(std::ptr::null(), |c| c.as_ptr())
}

/// The architecture: "world_tokens" or "qwen_gr00t" (NULL for a NULL handle).
///
/// # Safety
/// `policy` is NULL or an open handle.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_architecture(policy: *const wt_policy) -> *const c_char {
    unsafe { policy.as_ref() }.map_or(std::ptr::null(), |p| p.architecture.as_ptr())
}

/// The adapter the policy runs on, in words (NULL for a NULL handle).
///
/// # Safety
/// `policy` is NULL or an open handle.
#[no_mangle]
pub unsafe extern "C" fn wt_policy_adapter(policy: *const wt_policy) -> *const c_char {
    unsafe { policy.as_ref() }.map_or(std::ptr::null(), |p| p.adapter.as_ptr())
}
