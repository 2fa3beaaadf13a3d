//! worldtokens-loader: everything between files on disk and the engine's tensors. So far:
//! memory-mapped safetensors checkpoints (single and sharded), the Qwen3-VL `config.json` and
//! `preprocessor_config.json`, the tokenizer, images (PNG and Pillow-exact JPEG decoding, PIL- and
//! PyTorch-exact antialiased bicubic) and the Qwen preprocessing (smart resize, normalization,
//! patchify in merge-block order).

pub mod checkpoint;
pub mod config;
pub mod error;
pub mod files;
pub mod image;
pub mod jpeg;
pub mod limits;
pub mod package;
pub mod policy;
pub mod preprocess;
pub mod pt;
pub mod tokenizer;
pub mod writer;

pub use crate::image::{resize_bicubic, Resampler, Rgb8};
pub use checkpoint::{Checkpoint, FileDtype, TensorData};
pub use config::{Qwen3VlConfig, TextConfig, VisionConfig};
pub use error::{LoadError, Result};
pub use package::{Package, PackageFormat};
pub use policy::{ActionStatistics, Architecture, NormMode, PolicyConfig, VlmFeatures};
pub use preprocess::{smart_resize, Patches, PreprocessConfig};
pub use pt::{PtArchive, PtDtype, PtTensor};
pub use tokenizer::Tokenizer;
