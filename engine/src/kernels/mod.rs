//! Kernel launchers: each checks shapes and dtypes, picks the specialization for this adapter and
//! records one dispatch. Model code calls these; the engine owns compilation and caching.

mod attention;
mod elementwise;
mod gemm;
mod norm;
mod rope;
mod rows;

pub use attention::{attention, Attention, Mask};
pub use elementwise::{activation, add, axpy, copy, euler_step, mul, scale, swiglu};
pub use gemm::{linear, Epilogue};
pub use norm::{adaln, layer_norm, norm, rms_norm, Modulation, Norm, NormKind};
pub use rope::rope;
pub use rows::{gather_rows, scatter_rows, sinusoidal, Sinusoid};

use crate::engine::{Caps, Tuning};
use crate::error::{Error, Result};
use crate::shader::KernelKey;
use crate::tensor::{DType, Tensor};

/// The GEMMs that dominate each part of the policy at its deployed geometry (two 224×224 views,
/// a ~20-token instruction): (label, M, K, N). Benchmarks and `worldtokens kernels` time these.
pub const POLICY_GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("vision qkv", 512, 1024, 3072),
    ("vision fc1", 512, 1024, 4096),
    ("text q/o", 170, 2048, 2048),
    ("text gate/up", 170, 2048, 6144),
    ("adapter", 256, 2048, 2048),
    ("head ffn", 41, 768, 3072),
];

/// Fused activation of a GEMM epilogue or an element-wise kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    None,
    /// `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))` (PyTorch `gelu(approximate="tanh")`).
    GeluTanh,
    /// `0.5·x·(1 + erf(x/√2))` (PyTorch `nn.GELU()`).
    GeluErf,
    /// `x·σ(x)` (SiLU, swish).
    Silu,
    Relu,
}

impl Activation {
    pub const ALL: [Activation; 5] =
        [Activation::None, Activation::GeluTanh, Activation::GeluErf, Activation::Silu, Activation::Relu];

    pub(crate) fn id(self) -> u32 {
        self as u32
    }

    /// The same function in f64, for CPU references.
    pub fn apply(self, x: f64) -> f64 {
        match self {
            Activation::None => x,
            Activation::GeluTanh => {
                0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
            }
            Activation::GeluErf => 0.5 * x * (1.0 + crate::reference::erf(x / std::f64::consts::SQRT_2)),
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::Relu => x.max(0.0),
        }
    }
}

pub(crate) fn check(cond: bool, msg: impl FnOnce() -> String) -> Result<()> {
    if cond {
        Ok(())
    } else {
        Err(Error::Shape(msg()))
    }
}

pub(crate) fn f32_only(ts: &[(&Tensor, &str)], op: &str) -> Result<()> {
    for (t, role) in ts {
        t.expect_dtype(DType::F32, &format!("{op} {role}"))?;
    }
    Ok(())
}

pub(crate) fn u32_of(v: usize, what: &str) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::Limit(format!("{what} = {v} does not fit the kernels' 32-bit indices")))
}

/// Split a row count over grid y (and z past the per-dimension limit); kernels recombine it as
/// `y + z·65535`.
pub(crate) fn rows_grid(rows: u32) -> (u32, u32) {
    if rows <= 65535 {
        (rows, 1)
    } else {
        (65535, rows.div_ceil(65535))
    }
}

/// Every specialization the launchers can produce for these tunings and capabilities: the
/// portability test translates each one to every backend's shading language.
pub fn all_specializations(tunings: &[Tuning], caps: &[Caps]) -> Vec<KernelKey> {
    let mut keys = Vec::new();
    for t in tunings {
        for c in caps {
            keys.extend(gemm::keys(t));
            keys.extend(norm::keys(t, c));
            keys.extend(attention::keys());
            keys.extend(rope::keys());
            keys.extend(elementwise::keys());
            keys.extend(rows::keys());
        }
    }
    keys.sort();
    keys.dedup();
    keys
}
