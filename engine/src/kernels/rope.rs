//! Rotary embedding (rotate-half) applied in place from per-row cos/sin tables.

use super::support::{check, f32_only, params, rows_grid, u32_of};
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::{Kernel, KernelKey};
use crate::tensor::Tensor;
use crate::tuning::{Caps, Tuning};

const WG: u32 = 64;

params! {
    struct Params {
        rows: u32,
        heads: u32,
        half: u32,
        x_off: u32,
        x_stride: u32,
        head_stride: u32,
        t_off: u32,
        t_stride: u32,
        q_heads: u32,
        nq_off: u32,
        nk_off: u32,
        eps: f32,
    }
}

/// The rotary-embedding kernel (with the per-head RMSNorm before it).
pub(crate) const KERNEL: Kernel =
    Kernel { file: "rope.wgsl", params: Params::LAYOUT, inline_params: false, specializations: keys };

fn key(norm: bool) -> KernelKey {
    KernelKey::new(&KERNEL, &[("WG", WG), ("NORM", norm as u32)])
}

pub(crate) fn keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    vec![key(false), key(true)]
}

/// Per-head RMSNorm before the rotation (Qwen3's q_norm / k_norm): heads `0..q_heads` use the
/// weight `q`, the rest `k` (both head_dim long).
#[derive(Clone, Copy, Debug)]
pub struct HeadNorm<'a> {
    pub q: &'a Tensor,
    pub k: &'a Tensor,
    pub q_heads: usize,
    pub eps: f32,
}

/// Rotate `x` (rows × (heads·head_dim) view, e.g. the q or k columns of a fused projection) in place.
/// `cos` and `sin` are (rows, head_dim/2): the angles of each row's position (vision 2-D RoPE and the
/// text model's interleaved MRoPE are both expressed this way by the host).
pub fn rope(rec: &mut Recorder, x: &Tensor, heads: usize, head_dim: usize, cos: &Tensor, sin: &Tensor) -> Result<()> {
    record(rec, x, heads, head_dim, None, cos, sin)
}

/// [`rope`] after a per-head RMSNorm: one dispatch for Qwen3's q_norm, k_norm and MRoPE on the
/// adjacent q and k columns of a q | k | v projection.
pub fn rope_normed(
    rec: &mut Recorder,
    x: &Tensor,
    heads: usize,
    head_dim: usize,
    norm: &HeadNorm,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<()> {
    record(rec, x, heads, head_dim, Some(norm), cos, sin)
}

fn record(
    rec: &mut Recorder,
    x: &Tensor,
    heads: usize,
    head_dim: usize,
    norm: Option<&HeadNorm>,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<()> {
    f32_only(&[(x, "input"), (cos, "cos"), (sin, "sin")], "rope")?;
    let rows = x.rows();
    check(head_dim.is_multiple_of(2) && x.cols() == heads * head_dim, || {
        format!("rope: `{}` has {} columns, expected {heads} heads × {head_dim} (even)", x.name(), x.cols())
    })?;
    let half = head_dim / 2;
    for t in [cos, sin] {
        check(t.rows() == rows && t.cols() == half, || {
            format!("rope: table `{}` is {:?}, expected ({rows}, {half})", t.name(), t.shape())
        })?;
    }
    let (xv, cv, sv) = (rec.view(x)?, rec.view(cos)?, rec.view(sin)?);
    check(cv.off == sv.off && cv.stride == sv.stride, || "rope: cos and sin tables must have the same layout".into())?;
    let mut params = Params {
        rows: u32_of(rows, "rope rows")?,
        heads: u32_of(heads, "heads")?,
        half: u32_of(half, "half head_dim")?,
        x_off: xv.off,
        x_stride: xv.stride,
        head_stride: u32_of(head_dim, "head_dim")?,
        t_off: cv.off,
        t_stride: cv.stride,
        q_heads: 0,
        nq_off: 0,
        nk_off: 0,
        eps: 0.0,
    };
    let mut bindings = vec![(1, xv), (2, cv), (3, sv)];
    let gx = match norm {
        None => u32_of((heads * half).div_ceil(WG as usize), "rope workgroups")?,
        Some(n) => {
            f32_only(&[(n.q, "q norm weight"), (n.k, "k norm weight")], "rope")?;
            for w in [n.q, n.k] {
                check(w.len() == head_dim, || {
                    format!("rope: norm weight `{}` has {} values, expected {head_dim}", w.name(), w.len())
                })?;
            }
            check(n.q_heads <= heads, || format!("rope: {} q heads of {heads}", n.q_heads))?;
            let (qv, kv) = (rec.view(n.q)?, rec.view(n.k)?);
            params.q_heads = u32_of(n.q_heads, "q heads")?;
            params.nq_off = qv.off;
            params.nk_off = kv.off;
            params.eps = n.eps;
            bindings.push((4, qv));
            bindings.push((5, kv));
            u32_of(heads.div_ceil(WG as usize), "rope workgroups")?
        }
    };
    let (gy, gz) = rows_grid(params.rows);
    let label = format!("rope {}", x.name());
    rec.dispatch(key(norm.is_some()), &label, &params, bindings, [gx, gy, gz])
}
