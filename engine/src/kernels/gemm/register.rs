//! The register GEMM (`shaders/gemm.wgsl`): a row block per workgroup, four columns per
//! invocation, x read as vec4 where it can be; up to `SMALL_M · Tuning::gemv_groups` rows, the
//! split-K form (row groups of 8, each group's invocations splitting K), which reads every weight
//! once per dispatch.

use super::spec::{Epilogue, Prologue};
use crate::error::Result;
use crate::kernels::support::{u32_of, Activation};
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

pub(super) fn key(
    t: &Tuning,
    small: bool,
    xvec: bool,
    wdt: u32,
    bias: bool,
    ep: Epilogue,
    norm: Prologue,
) -> KernelKey {
    let (wg, rows, groups) = if small { (t.gemv_wg, 0, t.gemv_groups) } else { (t.gemm_wg, t.gemm_rows, 1) };
    KernelKey::new(
        &KERNEL,
        &[
            ("WG", wg),
            ("ROWS", rows),
            ("RG", groups),
            ("SMALL", small as u32),
            ("XVEC", xvec as u32),
            ("WDT", wdt),
            ("BIAS", bias as u32),
            ("ACT", ep.act.id()),
            ("ACCUM", ep.accumulate as u32),
            ("GLU", ep.glu as u32),
            ("W_BINDING", 2),
        ]
        .into_iter()
        .chain(norm.defines())
        .collect::<Vec<_>>(),
    )
}

pub(crate) fn keys(t: &Tuning, _: &Caps) -> Vec<KernelKey> {
    let mut v = Vec::new();
    for small in [false, true] {
        for wdt in 0..3 {
            for bias in [false, true] {
                for xvec in [false, true] {
                    for norm in Prologue::all() {
                        for act in Activation::ALL {
                            for (accumulate, glu) in [(false, false), (true, false), (false, true)] {
                                let ep = Epilogue { act, accumulate, glu };
                                if norm.admits(ep) {
                                    v.push(key(t, small, xvec, wdt, bias, ep, norm));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    v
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
