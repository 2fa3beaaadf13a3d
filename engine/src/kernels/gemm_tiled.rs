//! The GEMM for hardware GPUs (`shaders/gemm_tiled.wgsl`): `y = act(x·Wᵀ + b)` or `y += …`, the
//! same computation as [`linear`](super::linear), with workgroup tiles staged through workgroup
//! memory, register tiles, and optionally cooperative matrices. The engine's path selection
//! (hardware adapters → here, software adapters → `linear`) is not made here; callers pick a
//! [`GemmPath`].

use super::gemm::Epilogue;
use super::support::{check, f32_only, params, u32_of, Activation};
use crate::engine::Caps;
use crate::error::{Error, Result};
use crate::graph::Recorder;
use crate::shader::KernelKey;
use crate::tensor::{DType, Tensor};

/// How the staged tiles are multiplied.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GemmPath {
    /// f32 operands and SIMT FMAs: 128 × 64 tiles, 256 invocations of 8 × 4 outputs. Results agree
    /// with `linear` to f32 rounding.
    Simt,
    /// f16 operands (x rounded to f16 while staging, W converted from its storage dtype), f32
    /// accumulation in `cm` × `cm` cooperative matrices (tensor cores), `cm` = 16 (64 × 64 tiles)
    /// or 8 (32 × 32 tiles), 128 invocations. Needs `Caps::coop_f16 == Some(cm)`. Values of x
    /// outside f16's range (|x| > 65504) become infinite; results carry f16 operand rounding
    /// (about 1e-3 of Σ|x·w|, see `engine/tests/gemm_tiled.rs`).
    Coop { cm: u32 },
    /// The cooperative path with its matrix step done by SIMT FMAs on the same f16-rounded tiles:
    /// what adapters without cooperative matrices (lavapipe, CI) can test of it. Not a fast path.
    CoopTwin { cm: u32 },
}

/// The tile geometry of a path: a workgroup computes `bm` × `bn` outputs in K steps of `bk`, each
/// of its invocations `tm` rows × 4 columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileGeometry {
    pub bm: u32,
    pub bn: u32,
    pub bk: u32,
    pub tm: u32,
}

impl TileGeometry {
    pub fn invocations(&self) -> u32 {
        (self.bm / self.tm) * (self.bn / 4)
    }
}

impl GemmPath {
    /// The cooperative path this device can run, if any.
    pub fn coop_for(caps: &Caps) -> Option<GemmPath> {
        caps.coop_f16.map(|cm| GemmPath::Coop { cm })
    }

    /// Every path a device with these capabilities can run (for tests and the portability check).
    pub fn all_for(caps: &Caps) -> Vec<GemmPath> {
        let mut v = vec![GemmPath::Simt, GemmPath::CoopTwin { cm: 16 }, GemmPath::CoopTwin { cm: 8 }];
        v.extend(GemmPath::coop_for(caps));
        v
    }

    /// The geometry of this path; an error for a cooperative size other than 16 or 8.
    pub fn geometry(self) -> Result<TileGeometry> {
        match self {
            GemmPath::Simt => Ok(TileGeometry { bm: 128, bn: 64, bk: 16, tm: 8 }),
            // Four subgroups of 32 each own a (2·cm)² block; TM follows from 128 invocations.
            GemmPath::Coop { cm: 16 } | GemmPath::CoopTwin { cm: 16 } => {
                Ok(TileGeometry { bm: 64, bn: 64, bk: 16, tm: 8 })
            }
            GemmPath::Coop { cm: 8 } | GemmPath::CoopTwin { cm: 8 } => {
                Ok(TileGeometry { bm: 32, bn: 32, bk: 16, tm: 2 })
            }
            GemmPath::Coop { cm } | GemmPath::CoopTwin { cm } => {
                Err(Error::Shape(format!("tiled GEMM: cooperative matrix size {cm} is not 16 or 8")))
            }
        }
    }

    fn half(self) -> bool {
        self != GemmPath::Simt
    }

    /// Bytes of workgroup memory the kernel declares (mirrors the WGSL constants).
    fn workgroup_bytes(self, g: TileGeometry, tile16: bool) -> u32 {
        let pad = if self.half() { 8 } else { 4 };
        let tiles = 2 * g.bk * (g.bm + pad + g.bn + pad);
        let cs = g.bm * (g.bn + 4);
        match self {
            GemmPath::Simt => 4 * tiles,
            GemmPath::Coop { cm } => 2 * tiles + 4 * cs + 4 * cm * cm,
            GemmPath::CoopTwin { .. } if tile16 => 2 * tiles + 4 * cs,
            GemmPath::CoopTwin { .. } => 4 * tiles.max(cs),
        }
    }
}

params! {
    "gemm_tiled.wgsl",
    struct TiledParams {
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
        pad0: u32,
        pad1: u32,
    }
}

/// The specialization of one path. `tile16`: the twin stages f16 arrays (needs SHADER_F16);
/// the cooperative path always does.
fn key(path: GemmPath, tile16: bool, wdt: u32, bias: bool, ep: Epilogue) -> Result<KernelKey> {
    let g = path.geometry()?;
    let (coop, cm) = match path {
        GemmPath::Coop { cm } => (true, cm),
        _ => (false, 0),
    };
    Ok(KernelKey::new(
        "gemm_tiled.wgsl",
        &[
            ("BM", g.bm),
            ("BN", g.bn),
            ("BK", g.bk),
            ("TM", g.tm),
            ("HALF", path.half() as u32),
            ("TILE16", (coop || (path.half() && tile16)) as u32),
            ("COOP", coop as u32),
            ("CM", cm),
            ("WDT", wdt),
            ("BIAS", bias as u32),
            ("ACT", ep.act.id()),
            ("ACCUM", ep.accumulate as u32),
            ("GLU", ep.glu as u32),
            ("W_BINDING", 2),
        ],
    ))
}

pub(super) fn keys(c: &Caps) -> Vec<KernelKey> {
    let mut v = Vec::new();
    for path in GemmPath::all_for(c) {
        for wdt in 0..3 {
            for bias in [false, true] {
                for act in Activation::ALL {
                    // Gated units overwrite their output (an MLP's hidden layer).
                    for (accumulate, glu) in [(false, false), (true, false), (false, true)] {
                        v.extend(key(path, c.f16, wdt, bias, Epilogue { act, accumulate, glu }));
                    }
                }
            }
        }
    }
    v
}

/// Record `y = act(x·Wᵀ + b)` (or `y +=` with `accumulate`) on the tiled GEMM. x: (M, K) f32 view,
/// W: (N, K) weight in f32/f16/bf16 made by `Engine::upload_weight`, b: (N) f32, y: (M, N) f32
/// view. With `glu`, W is (2N, K) and b (2N), the gate's rows then the up projection's, and
/// `y = act(x·W_gateᵀ + b_gate) · (x·W_upᵀ + b_up)` (as `linear`). Errors (never panics) on mismatched shapes, a cooperative path this device cannot run, or
/// a geometry over the adapter's workgroup limits.
pub fn linear_tiled(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    y: &Tensor,
    ep: Epilogue,
    path: GemmPath,
) -> Result<()> {
    f32_only(&[(x, "input"), (y, "output")], "linear_tiled")?;
    let (m, k) = (x.rows(), x.cols());
    let rows_per_col = if ep.glu { 2 } else { 1 };
    check(w.rows().is_multiple_of(rows_per_col), || {
        format!(
            "linear_tiled: a gated unit's weight `{}` needs an even row count (gate | up), has {}",
            w.name(),
            w.rows()
        )
    })?;
    check(!(ep.glu && ep.accumulate), || "linear_tiled: a gated unit cannot accumulate into its output".into())?;
    let n = w.rows() / rows_per_col;
    check(w.cols() == k, || {
        format!(
            "linear_tiled: input `{}` has {k} columns but weight `{}` is {:?} (out, in)",
            x.name(),
            w.name(),
            w.shape()
        )
    })?;
    check(y.rows() == m && y.cols() == n, || {
        format!("linear_tiled: output `{}` is {:?}, expected ({m}, {n})", y.name(), y.shape())
    })?;
    check(w.row_stride().is_multiple_of(8) && w.offset().is_multiple_of(8), || {
        format!("linear_tiled: weight `{}` rows are not 8-aligned; upload it with Engine::upload_weight", w.name())
    })?;
    if let Some(b) = bias {
        b.expect_dtype(DType::F32, "linear_tiled bias")?;
        let len = n * rows_per_col;
        check(b.len() == len, || format!("linear_tiled: bias `{}` has {} values, expected {len}", b.name(), b.len()))?;
    }
    let engine = rec.engine();
    let caps = engine.caps;
    if let GemmPath::Coop { cm } = path {
        if caps.coop_f16 != Some(cm) {
            return Err(Error::Limit(format!(
                "linear_tiled: the cooperative path with {cm}×{cm} matrices needs an adapter listing an f16 × f16 → \
                 f32 {cm}×{cm}×{cm} cooperative matrix with EXPERIMENTAL_COOPERATIVE_MATRIX, SHADER_F16 and \
                 SUBGROUP enabled; this device has {} (Caps::coop_f16 = {:?})",
                engine.gpu.describe(),
                caps.coop_f16
            )));
        }
    }
    let g = path.geometry()?;
    let limits = engine.limits();
    let bytes = path.workgroup_bytes(g, caps.f16);
    if g.invocations() > limits.max_compute_invocations_per_workgroup
        || g.invocations() > limits.max_compute_workgroup_size_x
        || bytes > limits.max_compute_workgroup_storage_size
    {
        return Err(Error::Limit(format!(
            "linear_tiled: {path:?} needs {} invocations and {bytes} bytes of workgroup memory per workgroup; this \
             adapter allows {} invocations and {} bytes",
            g.invocations(),
            limits.max_compute_invocations_per_workgroup.min(limits.max_compute_workgroup_size_x),
            limits.max_compute_workgroup_storage_size
        )));
    }
    let (xv, wv, yv) = (rec.view(x)?, rec.view(w)?, rec.view(y)?);
    let key = key(path, caps.f16, w.dtype().wdt()?, bias.is_some(), ep)?;
    let mut bindings = vec![(1, xv.clone()), (2, wv.clone()), (3, yv.clone())];
    let mut b_off = 0;
    if let Some(b) = bias {
        let bv = rec.view(b)?;
        b_off = bv.off;
        bindings.push((4, bv));
    }
    let params = TiledParams {
        m: u32_of(m, "rows")?,
        n: u32_of(n, "out features")?,
        k: u32_of(k, "in features")?,
        x_off: xv.off,
        x_stride: xv.stride,
        w_off: wv.off,
        w_stride: wv.stride,
        y_off: yv.off,
        y_stride: yv.stride,
        b_off,
        pad0: 0,
        pad1: 0,
    };
    // A gated unit's tile holds gate and up rows: half as many outputs.
    let out_cols = (g.bn / rows_per_col as u32) as usize;
    let grid = [
        u32_of(n.div_ceil(out_cols), "linear_tiled column tiles")?,
        u32_of(m.div_ceil(g.bm as usize), "linear_tiled row tiles")?,
        1,
    ];
    let label = format!("linear_tiled {}", w.name());
    rec.dispatch(key, &label, &params, bindings, grid)
}
