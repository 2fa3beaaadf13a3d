//! worldtokens-loader: everything between files on disk and the engine's tensors. So far: the
//! Qwen3-VL image preprocessing (decode, smart resize, PIL- and PyTorch-exact antialiased bicubic,
//! normalization, patchify in merge-block order).

pub mod error;
pub mod preprocess;

pub use error::{LoadError, Result};
pub use preprocess::{resize_bicubic, smart_resize, Patches, PreprocessConfig, Resampler, Rgb8};
