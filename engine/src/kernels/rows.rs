//! Row gather/scatter by index and sinusoidal features.

use super::support::{check, f32_only, params, rows_grid, u32_of};
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::{Kernel, KernelKey};
use crate::tensor::{DType, Tensor};
use crate::tuning::{Caps, Tuning};

const WG: u32 = 64;

params! {
    struct RowParams {
        n: u32,
        cols: u32,
        src_off: u32,
        src_stride: u32,
        src_rows: u32,
        y_off: u32,
        y_stride: u32,
        y_rows: u32,
    }
}

/// The row gather/scatter kernel.
pub(crate) const GATHER: Kernel =
    Kernel { file: "rows.wgsl", params: RowParams::LAYOUT, inline_params: false, specializations: row_keys };

fn row_key(scatter: bool, accumulate: bool, wdt: u32) -> KernelKey {
    KernelKey::new(
        &GATHER,
        &[("WG", WG), ("SCATTER", scatter as u32), ("ACCUM", accumulate as u32), ("WDT", wdt), ("W_BINDING", 1)],
    )
}

fn sin_key(cos_first: bool) -> KernelKey {
    KernelKey::new(&SINUSOID, &[("WG", WG), ("COS_FIRST", cos_first as u32)])
}

fn row_keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    let mut v: Vec<KernelKey> = (0..3).map(|w| row_key(false, false, w)).collect();
    v.push(row_key(true, false, 0));
    v.push(row_key(true, true, 0));
    v
}

fn sin_keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    vec![sin_key(false), sin_key(true)]
}

fn indices(idx: &Tensor, n: usize, op: &str) -> Result<()> {
    idx.expect_dtype(DType::U32, &format!("{op} indices"))?;
    check(idx.len() == n, || format!("{op}: `{}` has {} indices, expected {n}", idx.name(), idx.len()))
}

/// `y[i] = table[idx[i]]`. The table may be f32, f16 or bf16 (made by `Engine::upload_weight`);
/// indices past the table leave the row untouched.
pub fn gather_rows(rec: &mut Recorder, table: &Tensor, idx: &Tensor, y: &Tensor) -> Result<()> {
    f32_only(&[(y, "output")], "gather")?;
    indices(idx, y.rows(), "gather")?;
    check(table.cols() == y.cols(), || {
        format!("gather: table `{}` {:?} vs output `{}` {:?}", table.name(), table.shape(), y.name(), y.shape())
    })?;
    check(!table.dtype().is_quantized(), || {
        format!("gather: table `{}` is {}; tables stay unquantized", table.name(), table.dtype().name())
    })?;
    check(
        table.dtype() == DType::F32 || (table.row_stride().is_multiple_of(8) && table.offset().is_multiple_of(8)),
        || format!("gather: table `{}` rows are not 8-aligned; upload it with Engine::upload_weight", table.name()),
    )?;
    let (tv, iv, yv) = (rec.view(table)?, rec.view(idx)?, rec.view(y)?);
    check(iv.off == 0, || "gather: indices must start their buffer".into())?;
    let p = RowParams {
        n: u32_of(y.rows(), "rows")?,
        cols: u32_of(y.cols(), "cols")?,
        src_off: tv.off,
        src_stride: tv.stride,
        src_rows: u32_of(table.rows(), "table rows")?,
        y_off: yv.off,
        y_stride: yv.stride,
        y_rows: u32_of(y.rows(), "rows")?,
    };
    let (gy, gz) = rows_grid(p.n);
    let gx = u32_of(y.cols().div_ceil(WG as usize), "workgroups")?;
    let label = format!("gather {}", table.name());
    rec.dispatch(row_key(false, false, table.dtype().wdt()?), &label, &p, vec![(1, tv), (2, iv), (3, yv)], [gx, gy, gz])
}

/// `y[idx[i]] = src[i]`, or `+=` with `accumulate` (DeepStack injection). Indices past y are skipped.
pub fn scatter_rows(rec: &mut Recorder, src: &Tensor, idx: &Tensor, y: &Tensor, accumulate: bool) -> Result<()> {
    f32_only(&[(src, "input"), (y, "output")], "scatter")?;
    indices(idx, src.rows(), "scatter")?;
    check(src.cols() == y.cols(), || {
        format!("scatter: `{}` {:?} vs output `{}` {:?}", src.name(), src.shape(), y.name(), y.shape())
    })?;
    let (sv, iv, yv) = (rec.view(src)?, rec.view(idx)?, rec.view(y)?);
    check(iv.off == 0, || "scatter: indices must start their buffer".into())?;
    let p = RowParams {
        n: u32_of(src.rows(), "rows")?,
        cols: u32_of(src.cols(), "cols")?,
        src_off: sv.off,
        src_stride: sv.stride,
        src_rows: u32_of(src.rows(), "rows")?,
        y_off: yv.off,
        y_stride: yv.stride,
        y_rows: u32_of(y.rows(), "output rows")?,
    };
    let (gy, gz) = rows_grid(p.n);
    let gx = u32_of(src.cols().div_ceil(WG as usize), "workgroups")?;
    let label = format!("scatter {}", y.name());
    rec.dispatch(row_key(true, accumulate, 0), &label, &p, vec![(1, sv), (2, iv), (3, yv)], [gx, gy, gz])
}

/// Sinusoidal features `f_j = t·base^(−j/denom)`, j < half, written as [cos f, sin f] or
/// [sin f, cos f]. Diffusers' `Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=1)` is
/// `{half: 128, denom: 127, cos_first: true}`; the GR00T action encoder's is `{denom: half, cos_first: false}`.
#[derive(Clone, Copy, Debug)]
pub struct Sinusoid {
    pub half: usize,
    pub denom: f32,
    pub base: f32,
    pub cos_first: bool,
}

impl Sinusoid {
    /// `freq_j = exp(−ln(base)·j / denom)` with the exponent formed in f32 as PyTorch does
    /// (`-math.log(base) * arange(half) / denom`) and a correctly rounded exp.
    pub fn frequencies(&self) -> Vec<f32> {
        let ln = -(self.base as f64).ln() as f32;
        (0..self.half).map(|j| ((ln * j as f32 / self.denom) as f64).exp() as f32).collect()
    }
}

params! {
    struct SinParams {
        rows: u32,
        half: u32,
        t_off: u32,
        y_off: u32,
        y_stride: u32,
        f_off: u32,
        pad0: u32,
        pad1: u32,
    }
}

/// The sinusoidal-features kernel.
pub(crate) const SINUSOID: Kernel =
    Kernel { file: "sinusoid.wgsl", params: SinParams::LAYOUT, inline_params: false, specializations: sin_keys };

/// `y[r] = features(t[r])`: t is (rows) f32, y a (rows, 2·half) view.
pub fn sinusoidal(rec: &mut Recorder, s: &Sinusoid, t: &Tensor, y: &Tensor) -> Result<()> {
    f32_only(&[(t, "positions"), (y, "output")], "sinusoidal")?;
    check(t.len() == y.rows() && y.cols() == 2 * s.half, || {
        format!(
            "sinusoidal: positions `{}` ({}) vs output `{}` {:?}, expected ({}, {})",
            t.name(),
            t.len(),
            y.name(),
            y.shape(),
            t.len(),
            2 * s.half
        )
    })?;
    let freq = rec.engine().upload(&format!("{} frequencies", y.name()), &[s.half], &s.frequencies())?;
    let (tv, yv, fv) = (rec.view(t)?, rec.view(y)?, rec.view(&freq)?);
    let p = SinParams {
        rows: u32_of(y.rows(), "rows")?,
        half: u32_of(s.half, "half")?,
        t_off: tv.off,
        y_off: yv.off,
        y_stride: yv.stride,
        f_off: fv.off,
        pad0: 0,
        pad1: 0,
    };
    let gx = u32_of(s.half.div_ceil(WG as usize), "workgroups")?;
    let label = format!("sinusoidal {}", y.name());
    rec.dispatch(sin_key(s.cos_first), &label, &p, vec![(1, tv), (2, yv), (3, fv)], [gx, p.rows, 1])
}
