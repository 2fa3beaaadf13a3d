//! `y = act(x·Wᵀ + b)` or `y += act(x·Wᵀ + b)`, W in PyTorch (out, in) layout: one descriptor,
//! [`Linear`], for every GEMM the models record, and its two kernels: the register kernel
//! (`register`, shaders/gemm.wgsl) and the workgroup-tiled one (`tiled`, shaders/gemm_tiled.wgsl)
//! for hardware GPUs. Which one records a layer is the tuning's choice, measured per shape where
//! the adapter allows (`crate::tuner`); the checks, parameters and bindings are the same for both.

mod register;
mod spec;
mod tiled;

pub use register::SMALL_M;
pub use spec::{Batch, Epilogue, Euler};
pub use tiled::TileGeometry;

pub(crate) use register::KERNEL as REGISTER;
pub(crate) use tiled::KERNEL as TILED;

use super::norm::{FiniteFlag, Norm};
use super::support::{check, f32_only, u32_of};
use crate::choices::Choice;
use crate::engine::Engine;
use crate::error::Result;
use crate::graph::{Recorder, View};
use crate::rng::SplitMix64;
use crate::tensor::{DType, Tensor};
use crate::tuning::{GemmKernel, GemmPath, GemmShape};
use spec::{Params, Prologue, Variant};

/// A dispatch's bindings: (slot, view).
type Bindings = Vec<(u32, View)>;

/// One GEMM, `y = act(norm(x)·Wᵀ + b)` (or `y +=` with `epilogue.accumulate`), described once
/// and recorded with [`Linear::record`]. Start from [`Linear::new`] and set what the layer
/// fuses with struct update syntax:
///
/// ```ignore
/// Linear { bias: Some(&b), epilogue: Epilogue::SWIGLU, ..Linear::new(&x, &w, &y) }.record(rec)?;
/// ```
///
/// x: (M, K) f32 view; W: (N, K) weight in f32/f16/bf16/int8/int4 made by `Engine::upload_weight`
/// or `Engine::upload_quantized` (with a
/// gated epilogue, (2N, K) and b (2N): see [`Epilogue::glu`]); b: (N) f32; y: (M, N) f32 view.
#[derive(Clone, Copy, Debug)]
pub struct Linear<'a> {
    pub x: &'a Tensor,
    pub w: &'a Tensor,
    pub y: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    /// A norm (LayerNorm, RMSNorm, AdaLN; see [`super::norm`]) applied to each row of x as the
    /// GEMM reads it, so it costs no dispatch and no round trip of the normed rows through
    /// memory; with a flag, a non-finite row raises it as [`super::norm_flagged`] would.
    pub norm: Option<(&'a Norm<'a>, Option<FiniteFlag<'a>>)>,
    pub epilogue: Epilogue,
    /// `count` layers of one shape at once: x, W, b, y and the norm's parameters describe batch
    /// 0, the batch says how far on each next one is. The views must hold every batch: the
    /// launcher checks the last one fits.
    pub batch: Option<Batch>,
    /// Also add `dt · y` into the target (the flow's last GEMM of a step and its Euler update in
    /// one dispatch).
    pub euler: Option<Euler<'a>>,
    /// The kernel, whatever the tuning would choose (tests, benchmarks, the tuner); `None`: the
    /// engine's choice for the shape.
    pub kernel: Option<GemmKernel>,
}

impl<'a> Linear<'a> {
    /// `y = x·Wᵀ`: no bias, norm, activation, batch or Euler output; the tuned kernel.
    pub fn new(x: &'a Tensor, w: &'a Tensor, y: &'a Tensor) -> Linear<'a> {
        Linear { x, w, y, bias: None, norm: None, epilogue: Epilogue::NONE, batch: None, euler: None, kernel: None }
    }

    /// Check the description against its tensors and this device and record one dispatch (two
    /// where the tuning keeps norms out of GEMMs). Errors (never panics) on mismatched shapes,
    /// a kernel this device cannot run, or a geometry over the adapter's limits.
    pub fn record(&self, rec: &mut Recorder) -> Result<()> {
        // Without fused norms (the tuning's choice), the norm is its own dispatch into scratch.
        if let (Some((n, flag)), None, None) = (self.norm, self.batch, self.kernel) {
            if !rec.engine().tuning.fuse_norms {
                let normed = rec.scratch(&[self.x.rows(), self.x.cols()])?;
                super::norm::norm_flagged(rec, n, self.x, &normed, flag)?;
                return Linear { x: &normed, norm: None, ..*self }.record(rec);
            }
        }
        let dims = self.dims()?;
        let (m, n, _) = dims;
        let (ep, w) = (self.epilogue, self.w);
        let prologue = Prologue { euler: self.euler.is_some(), ..Prologue::of(self.norm) };
        check(prologue.admits(ep), || format!("linear: {ep:?} cannot go with a fused norm or Euler output"))?;
        let kernel = self.route(rec.engine(), dims)?;
        let t = rec.engine().tuning;
        let xv = rec.view(self.x)?;
        // The register kernel reads x as vec4 where it can; the tiled kernel stages it element-wise.
        let xvec = kernel == GemmKernel::Register && xv.off % 4 == 0 && xv.stride % 4 == 0;
        let (params, bindings, batches) = self.block(rec, dims, xvec)?;
        let variant = Variant { wdt: w.dtype().wdt()?, bias: self.bias.is_some(), norm: prologue, ep };
        match kernel {
            GemmKernel::Tiled(path) => {
                let (key, grid) = tiled::plan(rec.engine(), path, variant, (m, n), batches)?;
                rec.dispatch(key, &format!("linear_tiled {}", w.name()), &params, bindings, grid)
            }
            GemmKernel::Register => {
                let small = register::small(&t, m);
                let key = register::key(&t, small, xvec, variant);
                let grid = register::grid(&t, small, (m, n), batches)?;
                rec.dispatch(key, &format!("linear {}", w.name()), &params, bindings, grid)
            }
        }
    }

    /// (M, N, K) after checking x, W, y, the bias and the epilogue against each other.
    fn dims(&self) -> Result<(usize, usize, usize)> {
        let Linear { x, w, y, bias, epilogue: ep, .. } = *self;
        f32_only(&[(x, "input"), (y, "output")], "linear")?;
        let (m, k) = (x.rows(), x.cols());
        let rows_per_col = if ep.glu { 2 } else { 1 };
        check(w.rows().is_multiple_of(rows_per_col), || {
            format!(
                "linear: a gated unit's weight `{}` needs an even row count (gate | up), has {}",
                w.name(),
                w.rows()
            )
        })?;
        let n = w.rows() / rows_per_col;
        check(w.cols() == k, || {
            format!(
                "linear: input `{}` has {k} columns but weight `{}` is {:?} (out, in)",
                x.name(),
                w.name(),
                w.shape()
            )
        })?;
        check(y.rows() == m && y.cols() == n, || {
            format!("linear: output `{}` is {:?}, expected ({m}, {n})", y.name(), y.shape())
        })?;
        check(w.row_stride().is_multiple_of(8) && w.offset().is_multiple_of(8), || {
            format!("linear: weight `{}` rows are not 8-aligned; upload it with Engine::upload_weight", w.name())
        })?;
        if let Some(b) = bias {
            b.expect_dtype(DType::F32, "linear bias")?;
            let len = n * rows_per_col;
            check(b.len() == len, || format!("linear: bias `{}` has {} values, expected {len}", b.name(), b.len()))?;
        }
        check(!(ep.glu && ep.accumulate), || "linear: a gated unit cannot accumulate into its output".into())?;
        Ok((m, n, k))
    }

    /// The kernel that records this GEMM: the one it names, else the tuner's choice for its
    /// shape, else the fixed table's.
    fn route(&self, engine: &Engine, (m, n, k): (usize, usize, usize)) -> Result<GemmKernel> {
        if let Some(kernel) = self.kernel {
            return Ok(kernel);
        }
        let (w, t) = (self.w, engine.tuning);
        let shape = GemmShape {
            m,
            n,
            k,
            wdt: w.dtype(),
            glu: self.epilogue.glu,
            batches: self.batch.map_or(1, |b| b.count),
            // f32 weights ask for f32 arithmetic: the tuner offers the f16 paths only to weights
            // stored in 16 bits, and only when f16 holds every value.
            half_ok: w.dtype() != DType::F32 && w.fits_f16(),
        };
        // The fixed table's choice (the user's, if named); a weight beyond f16's range stays off
        // the f16 paths even there.
        let fixed = match t.tiled.filter(|_| m > t.tiled_min_rows as usize) {
            None => GemmKernel::Register,
            Some(p) if p != GemmPath::Simt && !w.fits_f16() => GemmKernel::Tiled(GemmPath::Simt),
            Some(p) => GemmKernel::Tiled(p),
        };
        choose_kernel(engine, shape, fixed)
    }

    /// The parameter block (`gemm_params.wgsl`) and the bindings of this GEMM, and its batch
    /// count, after checking that every batch, the norm and the Euler target fit.
    fn block(
        &self,
        rec: &mut Recorder,
        (m, n, k): (usize, usize, usize),
        xvec: bool,
    ) -> Result<(Params, Bindings, u32)> {
        let Linear { x, w, y, bias, norm, epilogue: ep, batch, euler, .. } = *self;
        let (xv, wv, yv) = (rec.view(x)?, rec.view(w)?, rec.view(y)?);
        let mut bindings = vec![(1, xv.clone()), (2, wv.clone()), (3, yv.clone())];
        let mut params = Params {
            m: u32_of(m, "rows")?,
            n: u32_of(n, "out features")?,
            k: u32_of(k, "in features")?,
            x_off: xv.off,
            x_stride: xv.stride,
            w_off: wv.off,
            w_stride: wv.stride,
            y_off: yv.off,
            y_stride: yv.stride,
            mod_group: 1,
            ..bytemuck::Zeroable::zeroed()
        };
        let batches = match batch {
            None => 1,
            Some(b) => {
                check(b.count >= 1, || "linear: a batch of no GEMMs".into())?;
                check(!xvec || b.x % 4 == 0, || {
                    "linear: a vec4-read x needs a batch stride that is a multiple of 4".into()
                })?;
                let last = b.count - 1;
                let rows_per_col = if ep.glu { 2 } else { 1 };
                // Every batch inside its tensors' bound windows: checked on the last one.
                let fits = |view: &View, eb: u64, stride: usize, extent: usize| {
                    (view.off as u64 + (last * stride + extent) as u64) * eb <= view.window.1
                };
                let what = |t: &Tensor| format!("linear: batch {last} of `{}` lies outside its buffer", t.name());
                check(fits(&xv, 4, b.x, (m - 1) * xv.stride as usize + k), || what(x))?;
                let w_extent = (n * rows_per_col - 1) * wv.stride as usize + k;
                let w_end = w.dtype().bytes_for(wv.off as usize + last * b.w_rows * wv.stride as usize + w_extent);
                check(w_end as u64 <= wv.window.1, || what(w))?;
                check(fits(&yv, 4, b.y, (m - 1) * yv.stride as usize + n), || what(y))?;
                if let Some(t) = bias {
                    check(fits(&rec.view(t)?, 4, b.bias, n * rows_per_col), || what(t))?;
                }
                if let Some((nm, _)) = norm {
                    for t in [nm.weight, nm.bias].into_iter().flatten() {
                        check(fits(&rec.view(t)?, 4, b.norm, k), || what(t))?;
                    }
                    check(nm.modulation.is_none(), || "linear: a batched GEMM's norm cannot be modulated".into())?;
                }
                params.x_bs = u32_of(b.x, "x batch stride")?;
                params.w_bs = u32_of(b.w_rows, "W batch stride")?;
                params.y_bs = u32_of(b.y, "y batch stride")?;
                params.b_bs = u32_of(b.bias, "bias batch stride")?;
                params.n_bs = u32_of(b.norm, "norm batch stride")?;
                // Every batch's weights are read: the step's weight traffic counts them all.
                bindings[1].1.weight_bytes *= b.count as u64;
                u32_of(b.count, "batches")?
            }
        };
        if let Some(st) = w.scale_tensor()? {
            let mut sv = rec.view(&st)?;
            if let Some(b) = batch {
                let end = (sv.off as usize + (b.count - 1) * b.w_rows * st.row_stride() + st.extent()) * 4;
                check(end as u64 <= sv.window.1, || {
                    format!("linear: batch {} of `{}`'s scales lies outside its buffer", b.count - 1, w.name())
                })?;
                sv.weight_bytes *= b.count as u64;
            }
            params.s_off = sv.off;
            params.g_shift = match w.dtype() {
                DType::Int4 { group } => group.trailing_zeros(),
                _ => 0,
            };
            bindings.push((10, sv));
        }
        if let Some(b) = bias {
            let bv = rec.view(b)?;
            params.b_off = bv.off;
            bindings.push((4, bv));
        }
        if let Some((n, flag)) = norm {
            let np = super::norm::bind(rec, n, flag, m, k, [5, 6, 7, 8], &mut bindings)?;
            params.nw_off = np.w_off;
            params.nb_off = np.b_off;
            params.scale_off = np.scale_off;
            params.shift_off = np.shift_off;
            params.mod_stride = np.mod_stride;
            params.mod_group = np.mod_group;
            params.eps = n.eps;
            params.flag_slot = np.flag_slot;
        }
        if let Some(eu) = euler {
            f32_only(&[(eu.target, "Euler target")], "linear")?;
            check(eu.target.rows() == m && eu.target.cols() == n && batch.is_none(), || {
                format!(
                    "linear: Euler target `{}` is {:?}, expected ({m}, {n}) (and no batch)",
                    eu.target.name(),
                    eu.target.shape()
                )
            })?;
            let ev = rec.view(eu.target)?;
            params.e_off = ev.off;
            params.e_stride = ev.stride;
            params.e_scale = eu.dt;
            bindings.push((9, ev));
        }
        Ok((params, bindings, batches))
    }
}

/// The GEMM kernel for `shape`: the user's, tuned, cached, or `fixed` (`crate::tuner`). A cached
/// choice this device cannot run (another file's, edited by hand) is ignored.
fn choose_kernel(engine: &Engine, shape: GemmShape, fixed: GemmKernel) -> Result<GemmKernel> {
    if engine.tuning.gemm_forced {
        return Ok(fixed);
    }
    let usable = |k: GemmKernel| k.runs_on(&engine.caps);
    crate::tuner::choose(engine, shape, fixed, usable, || measure(engine, shape, fixed))
}

/// Every GEMM kernel this device runs, timed at `s` on random inputs and checked against the
/// register kernel (f32 paths to 1e-4, the f16 paths to 2e-2 of the largest output).
fn measure(engine: &Engine, s: GemmShape, fixed: GemmKernel) -> Result<Choice<GemmKernel>> {
    let mut kernels = vec![GemmKernel::Register, GemmKernel::Tiled(GemmPath::Simt)];
    if s.half_ok {
        if engine.caps.f16 {
            kernels.push(GemmKernel::Tiled(GemmPath::SimtHalf));
        }
        kernels.extend(GemmPath::coop_for(&engine.caps).map(GemmKernel::Tiled));
    }
    let candidates: Vec<_> = kernels.iter().map(|&k| (k, k.name(), if k.half() { 2e-2 } else { 1e-4 })).collect();
    let mut rng = SplitMix64::new(0x7475_6e65 ^ (s.m * 31 + s.n * 7 + s.k) as u64);
    let w_rows = s.n * if s.glu { 2 } else { 1 };
    let x = engine.upload("tuning x", &[s.m, s.k], &rng.vec(s.m * s.k, 1.0))?;
    let w = engine.upload_weight_counted(
        "tuning W",
        &[s.batches * w_rows, s.k],
        s.wdt,
        &rng.vec(s.batches * w_rows * s.k, 1.0 / (s.k as f32).sqrt()),
        false,
    )?;
    let ep = if s.glu { Epilogue::SWIGLU } else { Epilogue::NONE };
    let batch = Batch { count: s.batches, x: 0, w_rows, y: s.m * s.n, bias: 0, norm: 0 };
    let record = |rec: &mut Recorder, k: GemmKernel, y: &Tensor| -> Result<()> {
        let w0 = w.slice_rows(0, w_rows)?;
        let y0 = y.slice_rows(0, s.m)?;
        let b = (s.batches > 1).then_some(&batch);
        Linear { epilogue: ep, batch: b.copied(), kernel: Some(k), ..Linear::new(&x, &w0, &y0) }.record(rec)
    };
    crate::tuner::pick(engine, &candidates, fixed, &record, &[s.batches * s.m, s.n])
}
