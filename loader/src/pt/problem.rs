//! How the `.pt` reader words its errors: each names the file, says what is wrong and what to do
//! about it, with the two remedies most messages end in ([`CORRUPT`], [`RESAVE`]). Its own file so
//! that the zip reader, the pickle machine and the archive API all report the same way without
//! depending on one another.

use crate::error::LoadError;
use std::fmt::Display;
use std::path::Path;

pub(super) const CORRUPT: &str = "the file is truncated or corrupt; copy or download it again";
pub(super) const RESAVE: &str = "re-save it with `torch.save(model.state_dict(), path)`, or convert it to safetensors";

/// The file a message is about.
pub(super) struct Cx<'p> {
    pub(super) path: &'p Path,
}

impl Cx<'_> {
    pub(super) fn err(&self, what: impl Display, todo: &str) -> LoadError {
        LoadError::Checkpoint(format!("{}: {what}; {todo}", self.path.display()))
    }
}

/// What is wrong and what to do, before the caller adds the file (and maybe the tensor).
pub(super) struct Problem {
    pub(super) what: String,
    pub(super) todo: &'static str,
}

impl Problem {
    pub(super) fn at(self, cx: &Cx) -> LoadError {
        cx.err(self.what, self.todo)
    }
}
