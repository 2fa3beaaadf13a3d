//! worldtokens-capi: World Tokens policies from C and C++ (`libworldtokens`, docs/C_API.md).
//!
//! Every function is `extern "C"`, takes plain C types, and reports failure as a [`wt_status`]
//! with an optional [`wt_error`] that carries the message. Nothing unwinds across the boundary: a
//! panic inside the library is caught and returned as `WT_ERROR_INTERNAL`. The header
//! `include/worldtokens.h` is generated from these sources by cbindgen (`tests/header.rs` fails
//! when it is stale), so the documentation below is also the header's.
//!
//! Threads: a [`wt_policy`] runs its steps on a device thread of its own
//! (`worldtokens_runtime::Runner`). Any number of threads may call every function but
//! `wt_policy_close` on one handle at once; their steps run one after another in arrival order.
//! Different handles share nothing and run independently. `wt_policy_close` must not overlap any
//! other call on the same handle. A [`wt_error`] belongs to the caller that received it.

// The items keep their C names, so the header and the Rust read the same.
#![allow(non_camel_case_types)]

mod boundary;
mod image;
mod policy;
mod step;

pub use boundary::{wt_error, wt_error_free, wt_error_message, wt_error_status, wt_status};
pub use image::{wt_image, wt_image_free, wt_image_load, wt_image_view};
pub use policy::{
    wt_info, wt_open_options, wt_policy, wt_policy_adapter, wt_policy_architecture, wt_policy_camera, wt_policy_close,
    wt_policy_dataset, wt_policy_info, wt_policy_open, wt_policy_prepare, wt_view_size,
};
pub use step::{wt_policy_act, wt_policy_act_batch, wt_policy_timing, wt_step, wt_view};

/// The version of this ABI. A program compares `wt_abi_version()` with the macro it was compiled
/// against; any change to a function's signature or a struct's layout increments it.
pub const WT_ABI_VERSION: u32 = 2;

/// The ABI version of the loaded library (`WT_ABI_VERSION` of the header it was built with).
#[no_mangle]
pub extern "C" fn wt_abi_version() -> u32 {
    WT_ABI_VERSION
}

/// The library's version, e.g. "0.1.0" (a static string; do not free it).
#[no_mangle]
pub extern "C" fn wt_version() -> *const std::ffi::c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}
