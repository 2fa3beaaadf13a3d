//! Rotary embedding (rotate-half) applied in place from per-row cos/sin tables.

use super::support::{check, f32_only, params, rows_grid, u32_of};
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::KernelKey;
use crate::tensor::Tensor;

const WG: u32 = 64;

params! {
    "rope.wgsl",
    struct Params {
        rows: u32,
        heads: u32,
        half: u32,
        x_off: u32,
        x_stride: u32,
        head_stride: u32,
        t_off: u32,
        t_stride: u32,
    }
}

fn key() -> KernelKey {
    KernelKey::new("rope.wgsl", &[("WG", WG)])
}

pub(super) fn keys() -> Vec<KernelKey> {
    vec![key()]
}

/// Rotate `x` (rows × (heads·head_dim) view, e.g. the q or k columns of a fused projection) in place.
/// `cos` and `sin` are (rows, head_dim/2): the angles of each row's position (vision 2-D RoPE and the
/// text model's interleaved MRoPE are both expressed this way by the host).
pub fn rope(rec: &mut Recorder, x: &Tensor, heads: usize, head_dim: usize, cos: &Tensor, sin: &Tensor) -> Result<()> {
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
    let params = Params {
        rows: u32_of(rows, "rope rows")?,
        heads: u32_of(heads, "heads")?,
        half: u32_of(half, "half head_dim")?,
        x_off: xv.off,
        x_stride: xv.stride,
        head_stride: u32_of(head_dim, "head_dim")?,
        t_off: cv.off,
        t_stride: cv.stride,
    };
    let (gy, gz) = rows_grid(params.rows);
    let gx = u32_of((heads * half).div_ceil(WG as usize), "rope workgroups")?;
    let label = format!("rope {}", x.name());
    rec.dispatch(key(), &label, &params, vec![(1, xv), (2, cv), (3, sv)], [gx, gy, gz])
}
