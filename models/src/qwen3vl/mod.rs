//! Qwen3-VL (docs/REFERENCE.md §2–§6): the vision tower, the language model and the prompt's
//! 3-D positions.

pub mod manifest;
pub mod positions;
pub mod prompt;
pub mod text;
pub mod vision;

pub use prompt::Prompt;
pub use text::{Sequences, Text, TextIo, VisionFeatures};
pub use vision::{Vision, VisionIo};
