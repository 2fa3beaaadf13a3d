//! `y = act(x·Wᵀ + b)` or `y += act(x·Wᵀ + b)`, W in PyTorch (out, in) layout.

use super::norm::{FiniteFlag, Norm, NormKind};
use super::support::{check, f32_only, params, u32_of, Activation};
use crate::choices::Choice;
use crate::engine::Engine;
use crate::error::Result;
use crate::graph::Recorder;
use crate::rng::SplitMix64;
use crate::shader::KernelKey;
use crate::tensor::{DType, Tensor};
use crate::tuning::{GemmKernel, GemmPath, GemmShape, Tuning};

/// What happens to `x·Wᵀ + b` before it is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Epilogue {
    pub act: Activation,
    /// Add into y (a residual connection) instead of overwriting it.
    pub accumulate: bool,
    /// Gated linear unit: W (and b) hold 2N rows, a gate's N then an up projection's N, and
    /// `y = act(x·W_gateᵀ + b_gate) · (x·W_upᵀ + b_up)` (SwiGLU with `act` SiLU).
    pub glu: bool,
}

impl Epilogue {
    pub const NONE: Epilogue = Epilogue { act: Activation::None, accumulate: false, glu: false };
    pub const RESIDUAL: Epilogue = Epilogue { act: Activation::None, accumulate: true, glu: false };
    /// SwiGLU: `silu(gate) · up` of a gate | up stacked weight.
    pub const SWIGLU: Epilogue = Epilogue { act: Activation::Silu, accumulate: false, glu: true };
    pub fn act(act: Activation) -> Epilogue {
        Epilogue { act, accumulate: false, glu: false }
    }
}

/// Rows per row group of the split-K path: it takes up to `SMALL_M · Tuning::gemv_groups` rows.
pub const SMALL_M: usize = 8;

params! {
    "gemm.wgsl",
    struct Params {
        m: u32,
        n: u32,
        k: u32,
        x_off: u32,
        x_stride: u32,
        w_off: u32,
        w_stride: u32,
        y_off: u32,
        y_stride: u32,
        b_off: u32,
        nw_off: u32,
        nb_off: u32,
        scale_off: u32,
        shift_off: u32,
        mod_stride: u32,
        mod_group: u32,
        eps: f32,
        flag_slot: u32,
        x_bs: u32,
        w_bs: u32,
        y_bs: u32,
        b_bs: u32,
        n_bs: u32,
        e_off: u32,
        e_stride: u32,
        e_scale: f32,
    }
}

/// A second output of a GEMM: `target += dt · y` once y is stored (an Euler step of a flow whose
/// velocity the GEMM computes), target shaped as y.
#[derive(Clone, Copy, Debug)]
pub struct Euler<'a> {
    pub target: &'a Tensor,
    pub dt: f32,
}

/// The tiled kernel binds the same parameter block (both include gemm_params.wgsl).
pub(super) const TILED_LAYOUT: super::support::ParamsLayout =
    super::support::ParamsLayout { shader: "gemm_tiled.wgsl", ..Params::LAYOUT };

/// Several GEMMs of one shape in one dispatch: batch `i` of `count` reads x, W, b and the fused
/// norm's weight and bias `i` strides on, and writes y `i·y` elements on. Strides are in elements
/// of the views' buffers (W's in rows); 0 shares a tensor between batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Batch {
    pub count: usize,
    pub x: usize,
    pub w_rows: usize,
    pub y: usize,
    pub bias: usize,
    pub norm: usize,
}

/// What a GEMM fuses beside its epilogue (its parts, without the tensors): the norm before it and
/// the Euler output after it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub(super) struct Prologue {
    /// 0 none, 1 LayerNorm, 2 RMSNorm (the shader's NORM).
    pub kind: u32,
    pub affine: bool,
    pub bias: bool,
    pub modulate: bool,
    pub flag: bool,
    /// The EULER second output.
    pub euler: bool,
}

impl Prologue {
    fn of(n: Option<(&Norm, Option<FiniteFlag>)>) -> Prologue {
        match n {
            None => Prologue::default(),
            Some((n, flag)) => Prologue {
                kind: if n.kind == NormKind::Layer { 1 } else { 2 },
                affine: n.weight.is_some(),
                bias: n.bias.is_some(),
                modulate: n.modulation.is_some(),
                flag: flag.is_some(),
                euler: false,
            },
        }
    }

    /// Its shader defines.
    pub(super) fn defines(self) -> [(&'static str, u32); 6] {
        [
            ("NORM", self.kind),
            ("NAFFINE", self.affine as u32),
            ("NBIAS", self.bias as u32),
            ("NMOD", self.modulate as u32),
            ("FLAG", self.flag as u32),
            ("EULER", self.euler as u32),
        ]
    }

    /// What the models fuse: LayerNorm with weight and bias, RMSNorm with a weight, the
    /// AdaLN-modulated and the plain LayerNorm, each with and without a finite flag; or the
    /// Euler output without a norm.
    pub(super) fn all() -> Vec<Prologue> {
        let mut v = vec![Prologue::default(), Prologue { euler: true, ..Prologue::default() }];
        for flag in [false, true] {
            for (kind, affine, bias, modulate) in
                [(1, true, true, false), (2, true, false, false), (1, false, false, true), (1, false, false, false)]
            {
                v.push(Prologue { kind, affine, bias, modulate, flag, euler: false });
            }
        }
        v
    }

    /// Whether an epilogue goes with these parts: a layer after a norm, or with an Euler output,
    /// overwrites its output and is not gated.
    pub(super) fn admits(self, ep: Epilogue) -> bool {
        (self.kind == 0 || !ep.accumulate) && (!self.euler || (!ep.accumulate && !ep.glu))
    }
}

fn key(t: &Tuning, small: bool, xvec: bool, wdt: u32, bias: bool, ep: Epilogue, norm: Prologue) -> KernelKey {
    let (wg, rows, groups) = if small { (t.gemv_wg, 0, t.gemv_groups) } else { (t.gemm_wg, t.gemm_rows, 1) };
    KernelKey::new(
        "gemm.wgsl",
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

pub(super) fn keys(t: &Tuning) -> Vec<KernelKey> {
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

/// Record `y = act(x·Wᵀ + b)` (or `y +=` with `accumulate`). x: (M, K) f32 view, W: (N, K) weight
/// in f32/f16/bf16 made by `Engine::upload_weight`, b: (N) f32, y: (M, N) f32 view. With `glu`,
/// W is (2N, K) and b (2N): see [`Epilogue::glu`].
pub fn linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
) -> Result<()> {
    record_on(rec, x, None, w, bias, y, ep, None, None, Route::Tuned)
}

/// [`linear`] of `norm(x)`: the norm (LayerNorm, RMSNorm, AdaLN; see [`super::norm`]) is applied to
/// each row of x as the GEMM reads it, so it costs no dispatch and no round trip of the normed
/// rows through memory. With `flag`, a non-finite row raises it as [`super::norm_flagged`] would.
#[allow(clippy::too_many_arguments)]
pub fn linear_normed(
    rec: &mut Recorder,
    norm: &Norm,
    flag: Option<FiniteFlag>,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
) -> Result<()> {
    record_on(rec, x, Some((norm, flag)), w, bias, y, ep, None, None, Route::Tuned)
}

/// [`linear_normed`] (or [`linear`] without a norm) for `batch.count` layers at once: x, W, b, y
/// and the norm's parameters describe batch 0, `batch` says how far on each next one is (see
/// [`Batch`]). The views must hold every batch: the launcher checks the last one fits.
#[allow(clippy::too_many_arguments)]
pub fn linear_batched(
    rec: &mut Recorder,
    norm: Option<(&Norm, Option<FiniteFlag>)>,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
    batch: &Batch,
) -> Result<()> {
    record_on(rec, x, norm, w, bias, y, ep, Some(batch), None, Route::Tuned)
}

/// [`linear`] (of `norm(x)` with a norm) that also adds `dt · y` into `euler.target` (see
/// [`Euler`]): the flow's last GEMM of a step and its Euler update in one dispatch.
#[allow(clippy::too_many_arguments)]
pub fn linear_euler(
    rec: &mut Recorder,
    norm: Option<(&Norm, Option<FiniteFlag>)>,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
    euler: Euler,
) -> Result<()> {
    record_on(rec, x, norm, w, bias, y, ep, None, Some(euler), Route::Tuned)
}

/// Which GEMM kernel records a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Route {
    /// The engine's tuning: the tiled kernel above its row threshold, else the register kernel.
    Tuned,
    /// The tiled kernel on this path, whatever the shape (tests, benchmarks, the tuner).
    Tiled(GemmPath),
    /// The register kernel, whatever the shape (the tuner's reference).
    Register,
}

/// Record `y = x·Wᵀ` (gated with `ep.glu`) on `kernel`, untuned: what the tuner times.
pub(crate) fn record_gemm_on(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    y: &Tensor,
    ep: Epilogue,
    batch: Option<&Batch>,
    kernel: GemmKernel,
) -> Result<()> {
    let route = match kernel {
        GemmKernel::Register => Route::Register,
        GemmKernel::Tiled(p) => Route::Tiled(p),
    };
    record_on(rec, x, None, w, None, y, ep, batch, None, route)
}

/// The shared launcher of both GEMM kernels: the checks, the parameters and the bindings are the
/// same; only the specialization and the grid differ.
#[allow(clippy::too_many_arguments)]
pub(super) fn record_on(
    rec: &mut Recorder,
    x: &Tensor,
    norm: Option<(&Norm, Option<FiniteFlag>)>,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
    batch: Option<&Batch>,
    euler: Option<Euler>,
    route: Route,
) -> Result<()> {
    f32_only(&[(x, "input"), (y, "output")], "linear")?;
    // Without fused norms (the tuning's choice), the norm is its own dispatch into scratch.
    if let (Some((n, flag)), None, Route::Tuned) = (norm, batch, route) {
        if !rec.engine().tuning.fuse_norms {
            let normed = rec.scratch(&[x.rows(), x.cols()])?;
            super::norm::norm_flagged(rec, n, x, &normed, flag)?;
            return record_on(rec, &normed, None, w, bias, y, ep, None, euler, route);
        }
    }
    let (m, k) = (x.rows(), x.cols());
    let rows_per_col = if ep.glu { 2 } else { 1 };
    check(w.rows().is_multiple_of(rows_per_col), || {
        format!("linear: a gated unit's weight `{}` needs an even row count (gate | up), has {}", w.name(), w.rows())
    })?;
    let n = w.rows() / rows_per_col;
    check(w.cols() == k, || {
        format!("linear: input `{}` has {k} columns but weight `{}` is {:?} (out, in)", x.name(), w.name(), w.shape())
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
    let prologue = Prologue { euler: euler.is_some(), ..Prologue::of(norm) };
    check(prologue.admits(ep), || format!("linear: {ep:?} cannot go with a fused norm or Euler output"))?;
    let t = rec.engine().tuning;
    let small = m <= SMALL_M * t.gemv_groups as usize;
    let tiled = match route {
        Route::Tiled(path) => Some(path),
        Route::Register => None,
        Route::Tuned => {
            let shape = GemmShape {
                m,
                n,
                k,
                wdt: w.dtype(),
                glu: ep.glu,
                batches: batch.map_or(1, |b| b.count),
                // f32 weights ask for f32 arithmetic: the tuner offers the f16 paths only to
                // weights stored in 16 bits, and only when f16 holds every value.
                half_ok: w.dtype() != DType::F32 && w.fits_f16(),
            };
            // The fixed table's choice (WORLDTOKENS_GEMM's, if set); a weight beyond f16's range
            // stays off the f16 paths even there.
            let fixed = match t.tiled.filter(|_| m > t.tiled_min_rows as usize) {
                None => GemmKernel::Register,
                Some(p) if p != GemmPath::Simt && !w.fits_f16() => GemmKernel::Tiled(GemmPath::Simt),
                Some(p) => GemmKernel::Tiled(p),
            };
            match choose_kernel(rec.engine(), shape, fixed)? {
                GemmKernel::Register => None,
                GemmKernel::Tiled(p) => Some(p),
            }
        }
    };
    let (xv, wv, yv) = (rec.view(x)?, rec.view(w)?, rec.view(y)?);
    // The register kernel reads x as vec4 where it can; the tiled kernel stages it element-wise.
    let xvec = tiled.is_none() && xv.off % 4 == 0 && xv.stride % 4 == 0;
    let wdt = w.dtype().wdt()?;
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
        b_off: 0,
        nw_off: 0,
        nb_off: 0,
        scale_off: 0,
        shift_off: 0,
        mod_stride: 0,
        mod_group: 1,
        eps: 0.0,
        flag_slot: 0,
        x_bs: 0,
        w_bs: 0,
        y_bs: 0,
        b_bs: 0,
        n_bs: 0,
        e_off: 0,
        e_stride: 0,
        e_scale: 0.0,
    };
    let batches = match batch {
        None => 1,
        Some(b) => {
            check(b.count >= 1, || "linear: a batch of no GEMMs".into())?;
            check(!xvec || b.x % 4 == 0, || {
                "linear: a vec4-read x needs a batch stride that is a multiple of 4".into()
            })?;
            let last = b.count - 1;
            // Every batch inside its tensors' bound windows: checked on the last one.
            let fits = |view: &crate::graph::View, eb: u64, stride: usize, extent: usize| {
                (view.off as u64 + (last * stride + extent) as u64) * eb <= view.window.1
            };
            let what = |t: &Tensor| format!("linear: batch {last} of `{}` lies outside its buffer", t.name());
            check(fits(&xv, 4, b.x, (m - 1) * xv.stride as usize + k), || what(x))?;
            let w_extent = (n * rows_per_col - 1) * wv.stride as usize + k;
            check(fits(&wv, w.dtype().bytes() as u64, b.w_rows * wv.stride as usize, w_extent), || what(w))?;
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
            for (slot, v) in bindings.iter_mut() {
                if *slot == 2 {
                    v.weight_bytes *= b.count as u64;
                }
            }
            u32_of(b.count, "batches")?
        }
    };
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
    if let Some(path) = tiled {
        let (key, grid) =
            super::gemm_tiled::plan(rec.engine(), path, wdt, bias.is_some(), ep, prologue, (m, n), batches)?;
        let label = format!("linear_tiled {}", w.name());
        return rec.dispatch(key, &label, &params, bindings, grid);
    }
    let key = key(&t, small, xvec, wdt, bias.is_some(), ep, prologue);
    let grid = if small {
        [u32_of(n.div_ceil(4), "linear workgroups")?, 1, batches]
    } else {
        let cols = 4 * t.gemm_wg as usize;
        [
            u32_of(n.div_ceil(cols), "linear workgroups")?,
            u32_of(m.div_ceil(t.gemm_rows as usize), "linear row blocks")?,
            batches,
        ]
    };
    let label = format!("linear {}", w.name());
    rec.dispatch(key, &label, &params, bindings, grid)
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
        record_gemm_on(rec, &x, &w0, &y0, ep, b, k)
    };
    crate::tuner::pick(engine, &candidates, fixed, &record, &[s.batches * s.m, s.n])
}
