//! Errors of building and running models: the engine's and the loader's, passed through.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    Engine(worldtokens_engine::Error),
    Load(worldtokens_loader::LoadError),
    /// Inputs that do not fit the model (wrong image count, grid, sequence length …).
    Input(String),
    /// A control step produced a NaN or an infinity; the message names the first stage it
    /// appeared in. No actions are returned from such a step.
    NonFinite(String),
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::Engine(e) => e.fmt(f),
            ModelError::Load(e) => e.fmt(f),
            ModelError::Input(m) => write!(f, "input: {m}"),
            ModelError::NonFinite(m) => write!(f, "non-finite values: {m}"),
        }
    }
}

impl std::error::Error for ModelError {}

impl From<worldtokens_engine::Error> for ModelError {
    fn from(e: worldtokens_engine::Error) -> Self {
        ModelError::Engine(e)
    }
}

impl From<worldtokens_loader::LoadError> for ModelError {
    fn from(e: worldtokens_loader::LoadError) -> Self {
        ModelError::Load(e)
    }
}
