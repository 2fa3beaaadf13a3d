//! The backward pass's own kernels (the vector-Jacobian product of the action expert, real-time
//! chunking: docs/DESIGN.md, "Guided flow"): the gradient of a LayerNorm's input, and weight
//! matrices transposed bit for bit (`transposed_weight`), so that `dx = dy·W` is the forward GEMM
//! on `Wᵀ`. The
//! activations' gradients are element-wise (`activation_grad`), attention's is with attention
//! (`attention_grad`).

use super::norm::Modulation;
use super::support::{check, f32_only, params, rows_grid, u32_of};
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::graph::Recorder;
use crate::shader::{Kernel, KernelKey};
use crate::tensor::{DType, Tensor};
use crate::tuning::{Caps, Tuning};

params! {
    struct NormGradParams {
        rows: u32,
        cols: u32,
        x_off: u32,
        x_stride: u32,
        dy_off: u32,
        dy_stride: u32,
        dx_off: u32,
        dx_stride: u32,
        w_off: u32,
        scale_off: u32,
        /// Row stride of the modulation rows; 0 broadcasts one row to every row.
        mod_stride: u32,
        /// Rows sharing one modulation row.
        mod_group: u32,
        eps: f32,
        pad0: u32,
        pad1: u32,
        pad2: u32,
    }
}

/// The LayerNorm backward kernel.
pub(crate) const NORM_GRAD: Kernel =
    Kernel { file: "norm_grad.wgsl", params: NormGradParams::LAYOUT, inline_params: false, specializations: norm_keys };

fn norm_key(t: &Tuning, c: &Caps, affine: bool, modulate: bool, accumulate: bool) -> KernelKey {
    KernelKey::new(
        &NORM_GRAD,
        &[
            ("WG", t.reduce_wg),
            ("AFFINE", affine as u32),
            ("MODULATE", modulate as u32),
            ("ACCUMULATE", accumulate as u32),
            ("SUBGROUPS", c.subgroups as u32),
        ],
    )
}

fn norm_keys(t: &Tuning, c: &Caps) -> Vec<KernelKey> {
    let f = [false, true];
    f.iter().flat_map(|&a| f.iter().flat_map(move |&m| f.map(move |acc| norm_key(t, c, a, m, acc)))).collect()
}

/// How a LayerNorm's input gradient is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Write {
    /// `dx = …`
    Set,
    /// `dx += …` (a residual stream's gradient, collecting every branch).
    Accumulate,
}

/// The gradient of the input `x` of `y = LayerNorm(x)·(1 + scale)·weight + shift` (rows × cols
/// views) from `dy`, into `dx` (`write`: set or accumulate). `modulation`'s shift and any bias do
/// not reach x, so only its scale is read; it is the forward norm's, in its layout.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_grad(
    rec: &mut Recorder,
    x: &Tensor,
    dy: &Tensor,
    eps: f32,
    weight: Option<&Tensor>,
    modulation: Option<Modulation>,
    dx: &Tensor,
    write: Write,
) -> Result<()> {
    f32_only(&[(x, "input"), (dy, "output gradient"), (dx, "input gradient")], "layer norm grad")?;
    let (rows, cols) = (x.rows(), x.cols());
    for t in [dy, dx] {
        check(t.rows() == rows && t.cols() == cols, || {
            format!("layer norm grad: `{}` is {:?}, input `{}` is {:?}", t.name(), t.shape(), x.name(), x.shape())
        })?;
    }
    let (xv, gv, ov) = (rec.view(x)?, rec.view(dy)?, rec.view(dx)?);
    let mut params = NormGradParams {
        rows: u32_of(rows, "norm rows")?,
        cols: u32_of(cols, "norm width")?,
        x_off: xv.off,
        x_stride: xv.stride,
        dy_off: gv.off,
        dy_stride: gv.stride,
        dx_off: ov.off,
        dx_stride: ov.stride,
        w_off: 0,
        scale_off: 0,
        mod_stride: 0,
        mod_group: 1,
        eps,
        pad0: 0,
        pad1: 0,
        pad2: 0,
    };
    let mut bindings = vec![(1, xv), (2, gv), (3, ov)];
    if let Some(w) = weight {
        f32_only(&[(w, "weight")], "layer norm grad")?;
        check(w.len() == cols, || {
            format!("layer norm grad: weight `{}` has {} values, not {cols}", w.name(), w.len())
        })?;
        let v = rec.view(w)?;
        params.w_off = v.off;
        bindings.push((4, v));
    }
    if let Some(m) = modulation {
        f32_only(&[(m.scale, "scale")], "layer norm grad")?;
        let g = m.scale.rows();
        check(m.scale.cols() == cols && g >= 1 && rows.is_multiple_of(g), || {
            format!(
                "layer norm grad: scale `{}` {:?} must be (G, {cols}) with G dividing {rows}",
                m.scale.name(),
                m.scale.shape()
            )
        })?;
        let v = rec.view(m.scale)?;
        params.scale_off = v.off;
        params.mod_stride = if g == 1 { 0 } else { v.stride };
        params.mod_group = u32_of(rows / g, "modulation group")?;
        bindings.push((5, v));
    }
    let (t, c) = (rec.engine().tuning, rec.engine().caps);
    let key = norm_key(&t, &c, weight.is_some(), modulation.is_some(), write == Write::Accumulate);
    let (gx, gy) = rows_grid(params.rows);
    let label = format!("layer norm grad {}", dx.name());
    rec.dispatch(key, &label, &params, bindings, [gx, gy, 1])
}

params! {
    struct TransposeParams {
        /// The source's rows and columns.
        rows: u32,
        cols: u32,
        src_off: u32,
        src_stride: u32,
        dst_off: u32,
        dst_stride: u32,
        /// 32-bit words per destination row that hold elements (the source's rows, padded).
        words: u32,
        pad0: u32,
    }
}

/// The weight transpose kernel.
pub(crate) const TRANSPOSE: Kernel = Kernel {
    file: "transpose.wgsl",
    params: TransposeParams::LAYOUT,
    inline_params: false,
    specializations: transpose_keys,
};

const TRANSPOSE_WG: u32 = 64;

fn transpose_key(wdt: u32) -> KernelKey {
    KernelKey::new(&TRANSPOSE, &[("WG", TRANSPOSE_WG), ("WDT", wdt)])
}

fn transpose_keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    (0..3).map(transpose_key).collect()
}

/// `dst = srcᵀ`, bit for bit: `src` (rows, cols) a weight matrix (or a view of one), `dst` a
/// (cols, rows) weight of the same dtype (`Engine::weight_arena`), its row padding zeroed.
pub fn transpose_weight(rec: &mut Recorder, src: &Tensor, dst: &Tensor) -> Result<()> {
    if src.dtype() != dst.dtype() || src.dtype() == DType::U32 {
        return Err(Error::Shape(format!(
            "transpose: `{}` is {} and `{}` {}; both must be one weight dtype",
            src.name(),
            src.dtype().name(),
            dst.name(),
            dst.dtype().name()
        )));
    }
    let (rows, cols) = (src.rows(), src.cols());
    check(dst.rows() == cols && dst.cols() == rows, || {
        format!("transpose: `{}` {:?} must be {cols} × {rows}", dst.name(), dst.shape())
    })?;
    let (sv, dv) = (rec.view(src)?, rec.view(dst)?);
    let per_word = if src.dtype() == DType::F32 { 1 } else { 2 };
    check(dv.off % 2 == 0 && dv.stride % 2 == 0, || format!("transpose: `{}` is not a weight tensor", dst.name()))?;
    let words = (dst.row_stride() / per_word) as u32;
    let params = TransposeParams {
        rows: u32_of(rows, "rows")?,
        cols: u32_of(cols, "cols")?,
        src_off: sv.off,
        src_stride: sv.stride,
        dst_off: dv.off,
        dst_stride: dv.stride,
        words,
        pad0: 0,
    };
    let (gy, gz) = rows_grid(params.cols);
    let label = format!("transpose {}", src.name());
    let wdt = src.dtype().wdt()?;
    rec.dispatch(transpose_key(wdt), &label, &params, vec![(1, sv), (2, dv)], [words.div_ceil(TRANSPOSE_WG), gy, gz])
}

/// Whether [`transposed_weight`] can transpose `w`: not a quantized matrix, since Wᵀ of a
/// row-scaled matrix is column-scaled, a format no GEMM reads (the error names the way out).
pub fn check_transposable(w: &Tensor) -> Result<()> {
    if w.dtype().is_quantized() {
        return Err(Error::Shape(format!(
            "`{}` is {}: the backward pass (guided flow, real-time chunking) needs its matrices unquantized; \
             convert with `--keep 'action_model.*'` to keep the action expert in 16 bits",
            w.name(),
            w.dtype().name()
        )));
    }
    Ok(())
}

/// `w`ᵀ as a new weight of `w`'s dtype, transposed on the GPU bit for bit and ready when this
/// returns (the backward pass multiplies by it: `dx = dy·W` is the forward GEMM on `Wᵀ`). Its
/// values are `w`'s, so it shares `w`'s count of them against f16's range.
pub fn transposed_weight(e: &Engine, name: &str, w: &Tensor) -> Result<Tensor> {
    if !w.is_weight() {
        return Err(Error::Shape(format!("`{}` is not a weight matrix", w.name())));
    }
    check_transposable(w)?;
    let out = Tensor { range: w.range.clone(), ..e.weight_arena(name, &[w.cols(), w.rows()], w.dtype())? };
    let mut rec = e.recorder();
    transpose_weight(&mut rec, w, &out)?;
    rec.finish()?.run()?;
    Ok(out)
}
