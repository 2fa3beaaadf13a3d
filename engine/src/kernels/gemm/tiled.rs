//! The GEMM for hardware GPUs (`shaders/gemm_tiled.wgsl`): the computation of the register
//! kernel, with workgroup tiles staged through workgroup memory, register tiles, and optionally
//! cooperative matrices. The engine's `Tuning` sends GEMMs of more than `tiled_min_rows` rows here
//! on hardware adapters; `Linear::kernel` forces a path (tests, benchmarks, the tuner).

use super::spec::Variant;
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::kernels::support::u32_of;
use crate::shader::{Kernel, KernelKey};
use crate::tuning::{Caps, GemmPath, Tuning};

/// The tiled GEMM kernel (the register kernel's parameter block).
pub(crate) const KERNEL: Kernel = Kernel {
    file: "gemm_tiled.wgsl",
    params: super::spec::Params::LAYOUT,
    // Not inlined: llvmpipe, the one adapter that inlines, never takes this kernel from its fixed
    // table, and a pipeline per test shape made a cold CI run minutes longer.
    inline_params: false,
    specializations: keys,
};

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

/// The kernel's side of a path (`tuning::GemmPath` names them).
impl GemmPath {
    /// The geometry of this path; an error for a cooperative size other than 16 or 8.
    pub fn geometry(self) -> Result<TileGeometry> {
        match self {
            GemmPath::Simt | GemmPath::SimtHalf => Ok(TileGeometry { bm: 128, bn: 64, bk: 16, tm: 8 }),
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

    /// Bytes of workgroup memory the kernel declares (mirrors the WGSL constants).
    fn workgroup_bytes(self, g: TileGeometry, tile16: bool) -> u32 {
        let pad = if self.half() { 8 } else { 4 };
        let tiles = 2 * g.bk * (g.bm + pad + g.bn + pad);
        let cs = g.bm * (g.bn + 4);
        match self {
            GemmPath::Simt => 4 * tiles,
            GemmPath::SimtHalf => 2 * tiles,
            GemmPath::Coop { cm } => 2 * tiles + 4 * cs + 4 * cm * cm,
            GemmPath::CoopTwin { .. } if tile16 => 2 * tiles + 4 * cs,
            GemmPath::CoopTwin { .. } => 4 * tiles.max(cs),
        }
    }
}

/// The specialization of one path. `tile16`: the twin stages f16 arrays (needs SHADER_F16);
/// the cooperative path always does.
fn key(path: GemmPath, tile16: bool, v: Variant) -> Result<KernelKey> {
    let g = path.geometry()?;
    let (coop, cm) = match path {
        GemmPath::Coop { cm } => (true, cm),
        _ => (false, 0),
    };
    let defines: Vec<(&str, u32)> = [
        ("BM", g.bm),
        ("BN", g.bn),
        ("BK", g.bk),
        ("TM", g.tm),
        ("HALF", path.half() as u32),
        ("TILE16", (coop || (path.half() && tile16)) as u32),
        ("COOP", coop as u32),
        ("CM", cm),
        ("F16MUL", (path == GemmPath::SimtHalf) as u32),
    ]
    .into_iter()
    .chain(v.defines())
    .collect();
    Ok(KernelKey::new(&KERNEL, &defines))
}

pub(crate) fn keys(_: &Tuning, c: &Caps) -> Vec<KernelKey> {
    let paths = GemmPath::all_for(c);
    paths
        .into_iter()
        .flat_map(|path| Variant::all().into_iter().filter_map(move |v| key(path, c.f16, v).ok()))
        .collect()
}

/// The specialization and grid of a tiled GEMM of `m` × `n` outputs (`batches` of them), after
/// checking that this device can run `path`.
pub(super) fn plan(
    engine: &Engine,
    path: GemmPath,
    v: Variant,
    (m, n): (usize, usize),
    batches: u32,
) -> Result<(KernelKey, [u32; 3])> {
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
    if path == GemmPath::SimtHalf && !caps.f16 {
        return Err(Error::Limit(format!(
            "linear_tiled: the f16 SIMT path needs SHADER_F16, which this device ({}) does not have enabled",
            engine.gpu.describe()
        )));
    }
    let g = path.geometry()?;
    let limits = engine.limits();
    let bytes = path.workgroup_bytes(g, caps.f16) + if v.norm.kind != 0 { 8 * g.bm + 4 * g.invocations() } else { 0 };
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
    let key = key(path, caps.f16, v)?;
    // A gated unit's tile holds gate and up rows: half as many outputs.
    let out_cols = (g.bn / if v.ep.glu { 2 } else { 1 }) as usize;
    let grid = [
        u32_of(n.div_ceil(out_cols), "linear_tiled column tiles")?,
        u32_of(m.div_ceil(g.bm as usize), "linear_tiled row tiles")?,
        batches,
    ];
    Ok((key, grid))
}
