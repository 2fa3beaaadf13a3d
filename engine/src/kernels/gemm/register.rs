//! The register GEMM (`shaders/gemm.wgsl`): a row block per workgroup, four columns per
//! invocation, x read as vec4 where it can be; up to `SMALL_M · Tuning::gemv_groups` rows, the
//! split-K form (row groups of 8, each group's invocations splitting K), which reads every weight
//! once per dispatch.

use super::spec::Variant;
use crate::error::Result;
use crate::kernels::support::u32_of;
use crate::shader::{Kernel, KernelKey};
use crate::tuning::{Caps, Tuning};

/// Rows per row group of the split-K path: it takes up to `SMALL_M · Tuning::gemv_groups` rows.
pub const SMALL_M: usize = 8;

/// The register GEMM kernel.
pub(crate) const KERNEL: Kernel =
    Kernel { file: "gemm.wgsl", params: super::spec::Params::LAYOUT, inline_params: true, specializations: keys };

/// Whether `m` rows take the split-K form.
pub(super) fn small(t: &Tuning, m: usize) -> bool {
    m <= SMALL_M * t.gemv_groups as usize
}

pub(super) fn key(t: &Tuning, small: bool, xvec: bool, v: Variant) -> KernelKey {
    let (wg, rows, groups) = if small { (t.gemv_wg, 0, t.gemv_groups) } else { (t.gemm_wg, t.gemm_rows, 1) };
    let defines: Vec<(&str, u32)> =
        [("WG", wg), ("ROWS", rows), ("RG", groups), ("SMALL", small as u32), ("XVEC", xvec as u32)]
            .into_iter()
            .chain(v.defines())
            .collect();
    KernelKey::new(&KERNEL, &defines)
}

pub(crate) fn keys(t: &Tuning, _: &Caps) -> Vec<KernelKey> {
    let mut keys = Vec::new();
    for small in [false, true] {
        for xvec in [false, true] {
            keys.extend(Variant::all().into_iter().map(|v| key(t, small, xvec, v)));
        }
    }
    keys
}

/// The grid of `m` × `n` outputs, `batches` of them.
pub(super) fn grid(t: &Tuning, small: bool, (m, n): (usize, usize), batches: u32) -> Result<[u32; 3]> {
    Ok(if small {
        [u32_of(n.div_ceil(4), "linear workgroups")?, 1, batches]
    } else {
        let cols = 4 * t.gemm_wg as usize;
        [
            u32_of(n.div_ceil(cols), "linear workgroups")?,
            u32_of(m.div_ceil(t.gemm_rows as usize), "linear row blocks")?,
            batches,
        ]
    })
}
