//! Errors of loading and preprocessing: each says what was wrong and what to do.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum LoadError {
    /// An image that cannot be used: undecodable, empty, too large, or an unsupported layout.
    Image(String),
    /// A configuration value the engine does not support, or a malformed config file.
    Config(String),
    /// A checkpoint file that cannot be read, or a tensor that is missing or misshapen.
    Checkpoint(String),
    /// A missing or unusable tokenizer.
    Tokenizer(String),
}

pub type Result<T, E = LoadError> = std::result::Result<T, E>;

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LoadError::Image(m) => write!(f, "image: {m}"),
            LoadError::Config(m) => write!(f, "config: {m}"),
            LoadError::Checkpoint(m) => write!(f, "checkpoint: {m}"),
            LoadError::Tokenizer(m) => write!(f, "tokenizer: {m}"),
        }
    }
}

impl std::error::Error for LoadError {}
