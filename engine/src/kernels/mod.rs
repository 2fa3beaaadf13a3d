//! Kernel launchers: each checks shapes and dtypes, picks the specialization for this adapter and
//! records one dispatch. Model code calls these; the engine owns compilation and caching.

mod attention;
mod elementwise;
mod gemm;
mod norm;
mod rope;
mod rows;
mod support;

pub use attention::{
    attention, attention_projected, Attention, Mask, QProj, QkPrep, FUSED_Q_ROWS, LLVMPIPE_LOOP_LIMIT, MAX_HEAD_DIM,
};
pub use elementwise::{activation, add, axpy, copy, euler_step, mul, scale, swiglu};
pub use gemm::{Batch, Epilogue, Euler, Linear, TileGeometry, SMALL_M};
pub use norm::{adaln, layer_norm, norm, norm_flagged, rms_norm, FiniteFlag, Modulation, Norm, NormKind};
pub use rope::{rope, rope_normed, HeadNorm};
pub use rows::{gather_rows, scatter_rows, sinusoidal, Sinusoid};
pub use support::{Activation, ParamsLayout};

/// The tiled GEMM's paths are part of the engine's kernel vocabulary.
pub use crate::tuning::GemmPath;

use crate::shader::KernelKey;
use crate::tuning::{Caps, Tuning};

/// Every specialization the launchers can produce for these tunings and capabilities: the
/// portability test translates each one to every backend's shading language.
pub fn all_specializations(tunings: &[Tuning], caps: &[Caps]) -> Vec<KernelKey> {
    let mut keys = Vec::new();
    for t in tunings {
        for c in caps {
            keys.extend(gemm::register_keys(t, c));
            keys.extend(gemm::tiled_keys(t, c));
            keys.extend(norm::keys(t, c));
            keys.extend(attention::rows_keys(t, c));
            keys.extend(attention::flash_keys(t, c));
            keys.extend(rope::keys());
            keys.extend(elementwise::keys());
            keys.extend(rows::keys());
        }
    }
    keys.sort();
    keys.dedup();
    keys
}

/// Every launcher's parameter block as Rust lays it out: the layout test holds each to the WGSL
/// struct at binding 0 of its shader, in every specialization.
pub const PARAMS_LAYOUTS: &[ParamsLayout] = &[
    attention::RowsParams::LAYOUT,
    attention::FlashParams::LAYOUT,
    elementwise::Params::LAYOUT,
    gemm::Params::LAYOUT,
    gemm::TILED_LAYOUT,
    norm::Params::LAYOUT,
    rope::Params::LAYOUT,
    rows::RowParams::LAYOUT,
    rows::SinParams::LAYOUT,
];
