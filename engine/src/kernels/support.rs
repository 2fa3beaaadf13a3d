//! What every launcher shares: the fused activation and the argument checks.

use crate::error::{Error, Result};
use crate::tensor::{DType, Tensor};

/// Fused activation of a GEMM epilogue or an element-wise kernel. Its f64 form for the CPU
/// references, `Activation::apply`, is defined with them, in `reference`.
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

/// Declares a launcher's parameter block: a `#[repr(C)]` plain-old-data struct of scalar fields
/// (u32, i32, f32; doc comments allowed) and, from the same declaration, its `LAYOUT`, from
/// which the preprocessor generates the WGSL `struct Params` its kernel binds (`#params` in the
/// shader): the block is written once.
macro_rules! params {
    (struct $name:ident { $($(#[$meta:meta])* $field:ident: $ty:ident,)* }) => {
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        pub(crate) struct $name {
            $($(#[$meta])* pub(crate) $field: $ty,)*
        }

        impl $name {
            pub(crate) const LAYOUT: $crate::shader::ParamsLayout = $crate::shader::ParamsLayout {
                name: stringify!($name),
                size: std::mem::size_of::<$name>(),
                fields: &[$((stringify!($field), stringify!($ty), std::mem::offset_of!($name, $field))),*],
            };
        }
    };
}
pub(crate) use params;
