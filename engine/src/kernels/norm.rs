//! LayerNorm, RMSNorm (per row or per head) and the AdaLN modulation `norm(x)·(1 + scale) + shift`.

use super::support::{check, f32_only, params, rows_grid, u32_of};
use crate::error::{Error, Result};
use crate::graph::Recorder;
use crate::shader::{Kernel, KernelKey};
use crate::tensor::Tensor;
use crate::tuning::{Caps, Tuning};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKind {
    Layer,
    Rms,
}

/// AdaLN modulation. `scale` and `shift` are (G, cols) views of one buffer (typically the two
/// halves of one projection's output); G = 1 broadcasts to every row, otherwise each block of
/// `rows / G` consecutive rows uses its own row.
#[derive(Clone, Copy, Debug)]
pub struct Modulation<'a> {
    pub scale: &'a Tensor,
    pub shift: &'a Tensor,
}

#[derive(Clone, Copy, Debug)]
pub struct Norm<'a> {
    pub kind: NormKind,
    pub eps: f32,
    pub weight: Option<&'a Tensor>,
    pub bias: Option<&'a Tensor>,
    pub modulation: Option<Modulation<'a>>,
}

params! {
    struct Params {
        rows: u32,
        cols: u32,
        x_off: u32,
        x_stride: u32,
        y_off: u32,
        y_stride: u32,
        w_off: u32,
        b_off: u32,
        scale_off: u32,
        shift_off: u32,
        /// Row stride of the modulation vectors; 0 broadcasts one (scale, shift) pair to every row.
        mod_stride: u32,
        /// Rows sharing one modulation row (e.g. all tokens of a sequence); ignored when mod_stride = 0.
        mod_group: u32,
        eps: f32,
        /// Element of `flags` raised by FLAG.
        flag_slot: u32,
        pad1: u32,
        pad2: u32,
    }
}

/// The row-norm kernel (LayerNorm, RMSNorm, AdaLN).
pub(crate) const KERNEL: Kernel =
    Kernel { file: "norm.wgsl", params: Params::LAYOUT, inline_params: false, specializations: keys };

/// Where a norm reports a non-finite input: element `slot` of `flags` (an f32 tensor the caller
/// zeroes before each run) becomes 1.0 when any row it normalizes holds a NaN or an infinity, or
/// overflows its statistics. Norms read whole rows anyway, so this check costs one comparison per
/// row and no extra pass over the tensor.
#[derive(Clone, Copy, Debug)]
pub struct FiniteFlag<'a> {
    pub flags: &'a Tensor,
    pub slot: usize,
}

/// Which optional parts a norm specialization has.
#[derive(Clone, Copy)]
struct Variant {
    kind: NormKind,
    affine: bool,
    bias: bool,
    modulate: bool,
    flag: bool,
}

fn key(t: &Tuning, c: &Caps, v: Variant) -> KernelKey {
    KernelKey::new(
        &KERNEL,
        &[
            ("WG", t.reduce_wg),
            ("RMS", (v.kind == NormKind::Rms) as u32),
            ("AFFINE", v.affine as u32),
            ("BIAS", v.bias as u32),
            ("MODULATE", v.modulate as u32),
            ("FLAG", v.flag as u32),
            ("SUBGROUPS", c.subgroups as u32),
        ],
    )
}

pub(crate) fn keys(t: &Tuning, c: &Caps) -> Vec<KernelKey> {
    let mut v = Vec::new();
    for kind in [NormKind::Layer, NormKind::Rms] {
        for affine in [false, true] {
            for bias in [false, true] {
                for modulate in [false, true] {
                    for flag in [false, true] {
                        v.push(key(t, c, Variant { kind, affine, bias, modulate, flag }));
                    }
                }
            }
        }
    }
    v
}

/// Record `y = norm(x)` over the last dimension of x (rows × cols views; x and y must differ).
pub fn norm(rec: &mut Recorder, n: &Norm, x: &Tensor, y: &Tensor) -> Result<()> {
    norm_flagged(rec, n, x, y, None)
}

/// [`norm`], also raising `flag` when the input holds a non-finite value.
pub fn norm_flagged(rec: &mut Recorder, n: &Norm, x: &Tensor, y: &Tensor, flag: Option<FiniteFlag>) -> Result<()> {
    f32_only(&[(x, "input"), (y, "output")], "norm")?;
    let (rows, cols) = (x.rows(), x.cols());
    check(y.rows() == rows && y.cols() == cols, || {
        format!("norm: output `{}` is {:?}, input `{}` is {:?}", y.name(), y.shape(), x.name(), x.shape())
    })?;
    let (xv, yv) = (rec.view(x)?, rec.view(y)?);
    let mut bindings = vec![(1, xv.clone()), (2, yv.clone())];
    let b = bind(rec, n, flag, rows, cols, [3, 4, 5, 6], &mut bindings)?;
    let params = Params {
        rows: u32_of(rows, "norm rows")?,
        cols: u32_of(cols, "norm width")?,
        x_off: xv.off,
        x_stride: xv.stride,
        y_off: yv.off,
        y_stride: yv.stride,
        w_off: b.w_off,
        b_off: b.b_off,
        scale_off: b.scale_off,
        shift_off: b.shift_off,
        mod_stride: b.mod_stride,
        mod_group: b.mod_group,
        eps: n.eps,
        flag_slot: b.flag_slot,
        pad1: 0,
        pad2: 0,
    };
    let t = rec.engine().tuning;
    let c = rec.engine().caps;
    let variant = Variant {
        kind: n.kind,
        affine: n.weight.is_some(),
        bias: n.bias.is_some(),
        modulate: n.modulation.is_some(),
        flag: flag.is_some(),
    };
    let key = key(&t, &c, variant);
    let (gx, gy) = rows_grid(params.rows);
    let label = format!("norm {}", x.name());
    rec.dispatch(key, &label, &params, bindings, [gx, gy, 1])
}

/// Where a norm's parameters sit in their buffers, for a kernel's uniform block.
pub(super) struct Bound {
    pub w_off: u32,
    pub b_off: u32,
    pub scale_off: u32,
    pub shift_off: u32,
    pub mod_stride: u32,
    pub mod_group: u32,
    pub flag_slot: u32,
}

/// Check a norm over `rows` × `cols` inputs and append its weight, bias, modulation and flag
/// buffers at the binding numbers `slots` (in that order): shared by the norm kernel and the
/// GEMM that fuses a norm.
pub(super) fn bind(
    rec: &mut Recorder,
    n: &Norm,
    flag: Option<FiniteFlag>,
    rows: usize,
    cols: usize,
    slots: [u32; 4],
    bindings: &mut Vec<(u32, crate::graph::View)>,
) -> Result<Bound> {
    for (p, what) in [(n.weight, "weight"), (n.bias, "bias")] {
        if let Some(p) = p {
            f32_only(&[(p, what)], "norm")?;
            check(p.len() == cols, || format!("norm {what} `{}` has {} values, expected {cols}", p.name(), p.len()))?;
        }
    }
    check(!(n.kind == NormKind::Rms && n.bias.is_some()), || "RMSNorm has no bias".to_string())?;
    let mut b = Bound { w_off: 0, b_off: 0, scale_off: 0, shift_off: 0, mod_stride: 0, mod_group: 1, flag_slot: 0 };
    if let Some(w) = n.weight {
        let v = rec.view(w)?;
        b.w_off = v.off;
        bindings.push((slots[0], v));
    }
    if let Some(nb) = n.bias {
        let v = rec.view(nb)?;
        b.b_off = v.off;
        bindings.push((slots[1], v));
    }
    if let Some(m) = n.modulation {
        f32_only(&[(m.scale, "scale"), (m.shift, "shift")], "modulation")?;
        let g = m.scale.rows();
        check(m.scale.cols() == cols && m.shift.cols() == cols && m.shift.rows() == g, || {
            format!(
                "modulation `{}` {:?} / `{}` {:?} must both be (G, {cols})",
                m.scale.name(),
                m.scale.shape(),
                m.shift.name(),
                m.shift.shape()
            )
        })?;
        check(g >= 1 && rows.is_multiple_of(g), || {
            format!("modulation has {g} rows, which does not divide {rows} rows")
        })?;
        let (sv, hv) = (rec.view(m.scale)?, rec.view(m.shift)?);
        if sv.buffer != hv.buffer || sv.window != hv.window || sv.stride != hv.stride {
            return Err(Error::Shape(format!(
                "modulation scale `{}` and shift `{}` must be views of one tensor",
                m.scale.name(),
                m.shift.name()
            )));
        }
        b.scale_off = sv.off;
        b.shift_off = hv.off;
        b.mod_stride = if g == 1 { 0 } else { sv.stride };
        b.mod_group = u32_of(rows / g, "modulation group")?;
        bindings.push((slots[2], sv));
    }
    if let Some(f) = flag {
        f32_only(&[(f.flags, "flags")], "norm")?;
        check(f.flags.rows() == 1 && f.slot < f.flags.cols(), || {
            format!("flag slot {} is outside `{}` {:?}", f.slot, f.flags.name(), f.flags.shape())
        })?;
        let v = rec.view(f.flags)?;
        b.flag_slot = v.off + u32_of(f.slot, "flag slot")?;
        bindings.push((slots[3], v));
    }
    Ok(b)
}

/// LayerNorm with optional affine weight and bias.
pub fn layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
    y: &Tensor,
) -> Result<()> {
    norm(rec, &Norm { kind: NormKind::Layer, eps, weight, bias, modulation: None }, x, y)
}

/// RMSNorm with optional weight. For per-head norms (q_norm/k_norm) pass (S·H, D) views.
pub fn rms_norm(rec: &mut Recorder, x: &Tensor, weight: Option<&Tensor>, eps: f32, y: &Tensor) -> Result<()> {
    norm(rec, &Norm { kind: NormKind::Rms, eps, weight, bias: None, modulation: None }, x, y)
}

/// AdaLN: `LayerNorm(x) · (1 + scale) + shift` with no affine weights (the DiT's modulated norms).
pub fn adaln(rec: &mut Recorder, x: &Tensor, scale: &Tensor, shift: &Tensor, eps: f32, y: &Tensor) -> Result<()> {
    let modulation = Some(Modulation { scale, shift });
    norm(rec, &Norm { kind: NormKind::Layer, eps, weight: None, bias: None, modulation }, x, y)
}
