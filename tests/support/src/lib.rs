//! Test-only helpers shared by the crates' integration tests (a dev-dependency, never a
//! dependency): the engines the GPU tests run on (`engines`), the one way tests compare numbers
//! (`compare`), CPU-bound work over every core (`cores`), the fuzz driver (`fuzz`), strided test
//! tensors (`strided`), where the committed fixtures are, and tiny policy packages built from
//! them.

pub mod compare;
pub mod cores;
pub mod engines;
pub mod fuzz;
pub mod package;
pub mod strided;

use std::path::PathBuf;

/// A path under the repository's `tests/fixtures/`.
pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures").join(rel)
}
