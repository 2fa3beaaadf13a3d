//! Kernel launchers: each checks shapes and dtypes, picks the specialization for this adapter and
//! records one dispatch. Model code calls these; the engine owns compilation and caching.

mod attention;
mod elementwise;
mod gemm;
mod grad;
mod norm;
mod rope;
mod rows;
mod support;

pub use attention::{
    attention, attention_grad, attention_projected, Attention, AttentionGrads, Mask, QProj, QkPrep, FUSED_Q_ROWS,
    LLVMPIPE_LOOP_LIMIT, MAX_HEAD_DIM,
};
pub use elementwise::{activation, activation_grad, add, axpy, copy, euler_step, mul, scale, swiglu};
pub use gemm::{Batch, Epilogue, Euler, Linear, TileGeometry, SMALL_M};
pub use grad::{check_transposable, layer_norm_grad, transpose_weight, transposed_weight, Write};
pub use norm::{adaln, layer_norm, norm, norm_flagged, rms_norm, FiniteFlag, Modulation, Norm, NormKind};
pub use rope::{rope, rope_normed, HeadNorm};
pub use rows::{gather_rows, scatter_rows, sinusoidal, Sinusoid};
pub use support::Activation;

/// The tiled GEMM's paths are part of the engine's kernel vocabulary.
pub use crate::tuning::GemmPath;

use crate::shader::{Kernel, KernelKey};
use crate::tuning::{Caps, Tuning};

/// Every kernel the engine dispatches, one line each: the registration point. Each launcher file
/// defines its kernels (`Kernel`: file, parameter block, whether its parameters inline, its
/// specializations); adding a kernel is its WGSL file in `engine/shaders/`, its launcher file and
/// its line here (docs/DESIGN.md, "Adding a kernel").
pub const KERNELS: &[&Kernel] = &[
    &gemm::REGISTER,
    &gemm::TILED,
    &attention::ROWS,
    &attention::FLASH,
    &attention::GRAD,
    &norm::KERNEL,
    &grad::NORM_GRAD,
    &grad::TRANSPOSE,
    &rope::KERNEL,
    &elementwise::KERNEL,
    &rows::GATHER,
    &rows::SINUSOID,
];

/// Every specialization the launchers can produce for these tunings and capabilities: the
/// portability test translates each one to every backend's shading language.
pub fn all_specializations(tunings: &[Tuning], caps: &[Caps]) -> Vec<KernelKey> {
    let mut keys: Vec<KernelKey> = KERNELS
        .iter()
        .flat_map(|k| tunings.iter().flat_map(move |t| caps.iter().flat_map(move |c| (k.specializations)(t, c))))
        .collect();
    keys.sort();
    keys.dedup();
    keys
}
