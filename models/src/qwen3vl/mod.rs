//! Qwen3-VL (policy-reference.md §1–§3): the vision tower so far.

pub mod vision;

pub use vision::{Vision, VisionIo};
