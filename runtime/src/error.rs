//! Why a request failed: a field that does not fit the policy (each front end names the field in
//! its own spelling: `--state`, `observation/state`, `state=`), or the model's own error.

use std::fmt;
use worldtokens_models::ModelError;

/// A request's fields, for front ends to name in their own words.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Field {
    Images,
    Instruction,
    State,
    Noise,
    UnnormKey,
    /// Real-time chunking's previous actions, and its horizon and weight.
    Prefix,
    PrefixHorizon,
    MaxGuidance,
}

/// A field that does not fit the policy, and how.
#[derive(Clone, Debug, PartialEq)]
pub struct Invalid {
    pub field: Field,
    /// A sentence that reads on its own ("the policy needs a state of 7 values …").
    pub problem: String,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Error {
    Invalid(Invalid),
    Model(ModelError),
    /// The device thread could not start or has stopped.
    Stopped(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn invalid(field: Field, problem: impl Into<String>) -> Error {
        Error::Invalid(Invalid { field, problem: problem.into() })
    }

    /// Whether the caller's input is at fault (a Python `ValueError`, a client error), not the
    /// engine, the device or the package.
    pub fn is_input(&self) -> bool {
        matches!(self, Error::Invalid(_) | Error::Model(ModelError::Input(_)))
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Invalid(i) => f.write_str(&i.problem),
            Error::Model(e) => e.fmt(f),
            Error::Stopped(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Error {}

impl From<ModelError> for Error {
    fn from(e: ModelError) -> Self {
        Error::Model(e)
    }
}

impl From<worldtokens_engine::Error> for Error {
    fn from(e: worldtokens_engine::Error) -> Self {
        Error::Model(e.into())
    }
}

impl From<worldtokens_loader::LoadError> for Error {
    fn from(e: worldtokens_loader::LoadError) -> Self {
        Error::Model(e.into())
    }
}
