//! Which kernel runs: the engine's lowest layer, the vocabulary every other layer shares.
//!
//! What the kernels may use on a device (`Caps`), the fixed table per kind of adapter (`Tuning`),
//! how kernels receive their parameter block (`ParamsBinding`), the GEMM and attention kernels and
//! the shapes their choice depends on (`GemmKernel`, `AttentionKernel`, `GemmShape`,
//! `AttentionShape`), when kernels are measured (`Autotune`), and the one place the engine reads
//! its environment variables (`Environment::read`). Nothing here touches the device: the layers
//! above (device, engine, graph, tuner, kernels) decide with these words.

use crate::error::{Error, Result};
use crate::tensor::DType;

/// What the kernels may use on this device, after `DeviceOptions::no_optional_features`.
#[derive(Debug, Clone, Copy)]
pub struct Caps {
    pub subgroups: bool,
    pub timestamps: bool,
    pub timestamps_in_passes: bool,
    /// `SHADER_F16` is enabled: kernels may declare `enable f16;` (the tiled GEMM's f16 tiles).
    pub f16: bool,
    /// The size (16 or 8) of the square f16 × f16 → f32 cooperative matrix the tiled GEMM's
    /// cooperative path uses, when the adapter has one and the feature, f16 and subgroups are
    /// enabled (`Gpu::coop_f16_size`); None otherwise, and always with `no_optional_features`.
    pub coop_f16: Option<u32>,
}

/// How the tiled GEMM (`shaders/gemm_tiled.wgsl`) multiplies its staged tiles. The geometry and
/// workgroup memory of each path are the kernel's (`kernels::gemm_tiled`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GemmPath {
    /// f32 operands and SIMT FMAs: 128 × 64 tiles, 256 invocations of 8 × 4 outputs. Results agree
    /// with the register kernel to f32 rounding.
    Simt,
    /// The SIMT path's tiles and register tile with f16 operands: x rounded to f16 and W
    /// converted while staging, tiles in f16 (half the workgroup memory of `Simt`), products
    /// formed in f16 (`vec4<f16>` multiplies, packed on GPUs with fast f16) and accumulated in
    /// f32. Needs `Caps::f16`. Results carry the f16 rounding of operands and products (about
    /// 1e-3 of Σ|x·w|); values of |x| > 65504 become infinite, so the launcher keeps weights
    /// beyond f16's range off it (`Tensor::fits_f16`). Products below 2⁻¹⁴ are f16 subnormals
    /// (flushed to zero, an error below 2⁻¹⁴ each, on drivers that do not preserve f16
    /// denormals) and products beyond 65504 overflow: fine for normed activations times trained
    /// weights, and what the tuner's check on unit-scale inputs cannot see.
    SimtHalf,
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

impl GemmPath {
    /// The cooperative path this device can run, if any.
    pub fn coop_for(caps: &Caps) -> Option<GemmPath> {
        caps.coop_f16.map(|cm| GemmPath::Coop { cm })
    }

    /// Every path a device with these capabilities can run (for tests and the portability check).
    pub fn all_for(caps: &Caps) -> Vec<GemmPath> {
        let mut v = vec![GemmPath::Simt, GemmPath::CoopTwin { cm: 16 }, GemmPath::CoopTwin { cm: 8 }];
        if caps.f16 {
            v.push(GemmPath::SimtHalf);
        }
        v.extend(GemmPath::coop_for(caps));
        v
    }

    /// Whether its operands are rounded to f16.
    pub fn half(self) -> bool {
        self != GemmPath::Simt
    }
}

/// The GEMM path a user names for every shape (`DeviceOptions::gemm`, `WORLDTOKENS_GEMM`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmChoice {
    /// The register kernel (gemm.wgsl) everywhere.
    Register,
    /// The tiled SIMT path.
    Simt,
    /// The tiled path's f16-operand twin (needs f16: an error elsewhere).
    Simt16,
    /// Cooperative matrices (needs them: an error elsewhere).
    Coop,
}

impl GemmChoice {
    pub fn name(self) -> &'static str {
        match self {
            GemmChoice::Register => "register",
            GemmChoice::Simt => "simt",
            GemmChoice::Simt16 => "simt16",
            GemmChoice::Coop => "coop",
        }
    }

    /// `register`, `simt`, `simt16` or `coop`.
    pub fn parse(s: &str) -> Result<GemmChoice> {
        match s {
            "register" => Ok(GemmChoice::Register),
            "simt" => Ok(GemmChoice::Simt),
            "simt16" => Ok(GemmChoice::Simt16),
            "coop" => Ok(GemmChoice::Coop),
            other => {
                Err(Error::Device(format!("WORLDTOKENS_GEMM={other}: expected `register`, `simt`, `simt16` or `coop`")))
            }
        }
    }
}

/// Kernel shape choices per adapter type.
#[derive(Debug, Clone, Copy)]
pub struct Tuning {
    /// Rows of x per workgroup in the register GEMM.
    pub gemm_rows: u32,
    /// Invocations per workgroup in the register GEMM (each computes four columns).
    pub gemm_wg: u32,
    /// Invocations per workgroup in the split-K GEMM (few rows).
    pub gemv_wg: u32,
    /// Row groups of 8 in the split-K GEMM: it takes up to 8 · gemv_groups rows, each group's
    /// gemv_wg / gemv_groups invocations splitting K.
    pub gemv_groups: u32,
    /// Invocations per workgroup of row reductions (norms) and attention.
    pub reduce_wg: u32,
    /// The workgroup-tiled GEMM ([`GemmPath`]) for GEMMs of more than `tiled_min_rows` rows;
    /// `None` keeps every GEMM on the register kernel (gemm.wgsl).
    pub tiled: Option<GemmPath>,
    pub tiled_min_rows: u32,
    /// Attention on the flash kernel (flash.wgsl, q/k norm and RoPE fused) instead of
    /// attention.wgsl (one query row per invocation, which suits software rasterizers).
    pub flash: bool,
    /// Norms before a layer computed inside its GEMM (a `Linear` with a norm). Off, they are a
    /// norm dispatch into scratch then the plain GEMM: on software rasterizers, which normalize
    /// each x value once per column block (N / 256 times) at full cost, that is faster; on GPUs
    /// the normalization rides on the staging and saves a dispatch and a round trip.
    pub fuse_norms: bool,
    /// The user named the GEMM path ([`GemmChoice`]): it is used for every shape, untuned.
    pub gemm_forced: bool,
}

impl Tuning {
    /// Software rasterizers (lavapipe, llvmpipe, WARP) run a workgroup on one thread with SIMD
    /// lanes: uniform row loads and few large workgroups win there, and shared-memory tiling
    /// loses (docs/BENCHMARKS.md).
    pub const SOFTWARE: Tuning = Tuning {
        gemm_rows: 8,
        gemm_wg: 64,
        gemv_wg: 64,
        gemv_groups: 1,
        reduce_wg: 64,
        tiled: None,
        tiled_min_rows: 0,
        flash: false,
        fuse_norms: false,
        gemm_forced: false,
    };
    /// Hardware GPUs: more, smaller workgroups to fill the machine; up to 64 rows the split-K
    /// GEMM (every weight read once, N / 4 workgroups), above them the tiled GEMM (SIMT; its
    /// cooperative-matrix path is opted into with `GemmChoice::Coop` until it has been
    /// validated on hardware).
    pub const HARDWARE: Tuning = Tuning {
        gemm_rows: 4,
        gemm_wg: 64,
        gemv_wg: 128,
        gemv_groups: 8,
        reduce_wg: 128,
        tiled: Some(GemmPath::Simt),
        tiled_min_rows: 64,
        flash: true,
        fuse_norms: true,
        gemm_forced: false,
    };

    pub fn for_device(t: wgpu::DeviceType) -> Tuning {
        if t == wgpu::DeviceType::Cpu {
            Tuning::SOFTWARE
        } else {
            Tuning::HARDWARE
        }
    }

    /// The tuning for this device, with the GEMM path a user named (used for every shape,
    /// untuned: `crate::tuner`). A path the device cannot run is an error, never another path
    /// run in its place under its name.
    pub fn select(t: wgpu::DeviceType, caps: &Caps, gemm: Option<GemmChoice>) -> Result<Tuning> {
        let mut tuning = Tuning::for_device(t);
        let missing = |what: &str| {
            Error::Device(format!(
                "the GEMM path `{}` needs {what}, which this adapter does not offer (or optional features are \
                 off); name another (`register`, `simt`, `simt16` where f16 is, `coop` where cooperative \
                 matrices are), or leave WORLDTOKENS_GEMM unset",
                gemm.map(GemmChoice::name).unwrap_or_default()
            ))
        };
        match gemm {
            None => {}
            Some(GemmChoice::Register) => tuning.tiled = None,
            Some(GemmChoice::Simt) => tuning.tiled = Some(GemmPath::Simt),
            Some(GemmChoice::Simt16) if caps.f16 => tuning.tiled = Some(GemmPath::SimtHalf),
            Some(GemmChoice::Simt16) => return Err(missing("shader f16")),
            Some(GemmChoice::Coop) => {
                tuning.tiled = Some(GemmPath::coop_for(caps).ok_or_else(|| {
                    missing("an f16 × f16 → f32 cooperative matrix of size 8 or 16, with f16 and subgroups")
                })?)
            }
        }
        tuning.gemm_forced = gemm.is_some();
        if tuning.tiled.is_some() && tuning.tiled_min_rows == 0 {
            tuning.tiled_min_rows = 64;
        }
        Ok(tuning)
    }
}

/// How kernels receive their parameter block (`var p: Params` in every shader).
///
/// llvmpipe (Mesa 22) inlines the uniform values that bound a kernel's loops and compiles a new
/// variant of the kernel for them at every dispatch whose bindings changed, neither caching nor
/// freeing it: with uniform parameters, a graph of many dispatches of one kernel compiled code at
/// every replay, and memory grew without bound. Values read from storage are never inlined, but
/// then its compiler no longer sees constant loop bounds, which cost large dispatches speed
/// (`full` was about 11% slower). So on llvmpipe the engine does that specialization itself, once:
/// each distinct parameter block of a graph gets a pipeline with the values as a constant
/// (`Inline`), cached with the others, for the kernels whose definition says their parameters
/// inline (`kernels::KernelDef::inline_params`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamsBinding {
    /// A uniform buffer binding (hardware adapters).
    Uniform,
    /// A read-only storage buffer binding.
    Storage,
    /// A constant in the shader, one pipeline per distinct block; where the values cannot be
    /// written as one (a non-finite f32) or the shader does not compile with them, the kernel
    /// reads them from storage instead.
    Inline,
}

impl ParamsBinding {
    /// `uniform`, `storage` or `inline`.
    pub fn parse(s: &str) -> Result<ParamsBinding> {
        match s {
            "uniform" => Ok(ParamsBinding::Uniform),
            "storage" => Ok(ParamsBinding::Storage),
            "inline" => Ok(ParamsBinding::Inline),
            other => Err(Error::Device(format!(
                "WORLDTOKENS_PARAMS={other:?}: use uniform, storage or inline (or unset it for the adapter's default)"
            ))),
        }
    }

    /// The adapter's default: inlined on llvmpipe, a uniform binding elsewhere.
    pub fn default_for(info: &wgpu::AdapterInfo) -> ParamsBinding {
        if info.device_type == wgpu::DeviceType::Cpu && info.driver.contains("llvmpipe") {
            ParamsBinding::Inline
        } else {
            ParamsBinding::Uniform
        }
    }
}

/// When the engine measures kernels instead of taking its fixed table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Autotune {
    /// Cached choices where there are any; a shape without one is measured on hardware adapters
    /// with timestamps and takes the fixed table on software adapters.
    #[default]
    Auto,
    /// Measure every shape without a cached choice, on any adapter with timestamps.
    On,
    /// Measure every shape again, replacing the cached choices (`worldtokens tune --force`).
    Force,
    /// The fixed table only; the cache is neither read nor written.
    Off,
}

impl Autotune {
    /// `auto`, `on`, `force` or `off` (the values of `WORLDTOKENS_TUNE`).
    pub fn parse(s: &str) -> Result<Autotune> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Autotune::Auto),
            "on" => Ok(Autotune::On),
            "force" => Ok(Autotune::Force),
            "off" => Ok(Autotune::Off),
            _ => Err(Error::Device(format!("WORLDTOKENS_TUNE={s}: expected `auto`, `on`, `force` or `off`"))),
        }
    }
}

/// The engine's environment variables, read in this one place (every one has its
/// `DeviceOptions` field, which wins over it): `WORLDTOKENS_GEMM`, `WORLDTOKENS_TUNE`,
/// `WORLDTOKENS_PARAMS`, and wgpu's `WGPU_ADAPTER_NAME`. An empty variable counts as unset; a
/// value that is not one of the variable's words is an error naming it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Environment {
    pub gemm: Option<GemmChoice>,
    pub autotune: Option<Autotune>,
    pub params: Option<ParamsBinding>,
    pub adapter_name: Option<String>,
}

impl Environment {
    pub fn read() -> Result<Environment> {
        Environment::from_lookup(|name| std::env::var(name).ok())
    }

    /// The same from any lookup (tests give a map).
    pub fn from_lookup(var: impl Fn(&str) -> Option<String>) -> Result<Environment> {
        let set = |name: &str| var(name).filter(|v| !v.is_empty());
        Ok(Environment {
            gemm: set("WORLDTOKENS_GEMM").map(|v| GemmChoice::parse(&v)).transpose()?,
            autotune: set("WORLDTOKENS_TUNE").map(|v| Autotune::parse(&v)).transpose()?,
            params: set("WORLDTOKENS_PARAMS").map(|v| ParamsBinding::parse(&v)).transpose()?,
            adapter_name: var("WGPU_ADAPTER_NAME"),
        })
    }
}

/// What a GEMM's kernel choice depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GemmShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub wdt: DType,
    /// A gated unit: W holds 2N rows.
    pub glu: bool,
    pub batches: usize,
    /// Whether the weight may be rounded to f16 (no value beyond f16's range): only then are the
    /// f16 paths candidates.
    pub half_ok: bool,
}

/// As the cache file writes it (after `gemm `), and reports show it.
impl std::fmt::Display for GemmShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "m={} n={} k={} wdt={} glu={} batches={} half={}",
            self.m,
            self.n,
            self.k,
            self.wdt.name(),
            self.glu as u8,
            self.batches,
            self.half_ok as u8
        )
    }
}

/// A GEMM kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmKernel {
    /// gemm.wgsl (split-K for few rows).
    Register,
    Tiled(GemmPath),
}

impl GemmKernel {
    pub fn name(self) -> String {
        match self {
            GemmKernel::Register => "register".into(),
            GemmKernel::Tiled(GemmPath::Simt) => "simt".into(),
            GemmKernel::Tiled(GemmPath::SimtHalf) => "simt16".into(),
            GemmKernel::Tiled(GemmPath::Coop { cm }) => format!("coop{cm}"),
            GemmKernel::Tiled(GemmPath::CoopTwin { cm }) => format!("twin{cm}"),
        }
    }

    /// A name as [`Self::name`] writes it (the twins are never cached: they are not fast paths).
    pub fn parse(s: &str) -> Option<GemmKernel> {
        Some(match s {
            "register" => GemmKernel::Register,
            "simt" => GemmKernel::Tiled(GemmPath::Simt),
            "simt16" => GemmKernel::Tiled(GemmPath::SimtHalf),
            "coop16" => GemmKernel::Tiled(GemmPath::Coop { cm: 16 }),
            "coop8" => GemmKernel::Tiled(GemmPath::Coop { cm: 8 }),
            _ => return None,
        })
    }

    /// Operands rounded to f16 (results within 1e-2, not f32 rounding, of the reference).
    pub fn half(self) -> bool {
        matches!(self, GemmKernel::Tiled(p) if p.half())
    }

    /// Whether a device with these capabilities can run it (what a cached choice must pass).
    pub fn runs_on(self, caps: &Caps) -> bool {
        match self {
            GemmKernel::Register | GemmKernel::Tiled(GemmPath::Simt) => true,
            GemmKernel::Tiled(GemmPath::SimtHalf) => caps.f16,
            GemmKernel::Tiled(GemmPath::Coop { cm }) => caps.coop_f16 == Some(cm),
            GemmKernel::Tiled(GemmPath::CoopTwin { .. }) => false,
        }
    }
}

/// What an attention's kernel choice depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AttentionShape {
    pub sq: usize,
    pub skv: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub causal: bool,
}

/// As the cache file writes it (after `attention `), and reports show it.
impl std::fmt::Display for AttentionShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "sq={} skv={} heads={} kv_heads={} d={} causal={}",
            self.sq, self.skv, self.heads, self.kv_heads, self.head_dim, self.causal as u8
        )
    }
}

/// The key splits the flash kernel's split-KV form takes (keys in that many runs, then a
/// combine pass).
pub const SPLITS: [u32; 3] = [2, 4, 8];

/// An attention kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKernel {
    /// attention.wgsl: one query row per invocation.
    Rows,
    /// flash.wgsl: a block of query rows per workgroup, K/V tiles in workgroup memory; with
    /// `split` ≥ 2 (one of [`SPLITS`]), the keys in that many runs and a combine pass.
    Flash { split: u32 },
}

impl AttentionKernel {
    pub fn name(self) -> String {
        match self {
            AttentionKernel::Rows => "rows".into(),
            AttentionKernel::Flash { split: 0 } => "flash".into(),
            AttentionKernel::Flash { split } => format!("flash{split}"),
        }
    }

    pub fn parse(s: &str) -> Option<AttentionKernel> {
        match s {
            "rows" => Some(AttentionKernel::Rows),
            "flash" => Some(AttentionKernel::Flash { split: 0 }),
            _ => {
                let split = s.strip_prefix("flash")?.parse().ok()?;
                SPLITS.contains(&split).then_some(AttentionKernel::Flash { split })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_is_read_once_with_clear_errors() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            Environment::from_lookup(move |n| pairs.iter().find(|(k, _)| *k == n).map(|(_, v)| v.to_string()))
        };
        assert_eq!(env(&[]).unwrap(), Environment::default());
        let e = env(&[("WORLDTOKENS_GEMM", "simt16"), ("WORLDTOKENS_TUNE", "OFF"), ("WORLDTOKENS_PARAMS", "")]);
        let e = e.unwrap();
        assert_eq!((e.gemm, e.autotune, e.params), (Some(GemmChoice::Simt16), Some(Autotune::Off), None));
        let no_coop = Caps { subgroups: true, timestamps: true, timestamps_in_passes: true, f16: true, coop_f16: None };
        let cpu = wgpu::DeviceType::Cpu;
        let e = Tuning::select(cpu, &no_coop, Some(GemmChoice::Coop)).unwrap_err().to_string();
        assert!(e.contains("`coop` needs an f16 × f16 → f32 cooperative matrix"), "never SIMT under coop's name: {e}");
        let no_f16 = Caps { f16: false, ..no_coop };
        assert!(Tuning::select(cpu, &no_f16, Some(GemmChoice::Simt16)).unwrap_err().to_string().contains("shader f16"));
        let coop8 = Caps { coop_f16: Some(8), ..no_coop };
        assert_eq!(Tuning::select(cpu, &coop8, Some(GemmChoice::Coop)).unwrap().tiled, Some(GemmPath::Coop { cm: 8 }));
        let bad = env(&[("WORLDTOKENS_GEMM", "warp")]).unwrap_err().to_string();
        assert!(bad.contains("WORLDTOKENS_GEMM=warp") && bad.contains("`coop`"), "{bad}");
        let bad = env(&[("WORLDTOKENS_PARAMS", "push")]).unwrap_err().to_string();
        assert!(bad.contains("WORLDTOKENS_PARAMS=\"push\""), "{bad}");
        assert!(env(&[("WORLDTOKENS_TUNE", "maybe")]).is_err());
    }

    #[test]
    fn kernel_names_round_trip() {
        for k in [
            GemmKernel::Register,
            GemmKernel::Tiled(GemmPath::Simt),
            GemmKernel::Tiled(GemmPath::SimtHalf),
            GemmKernel::Tiled(GemmPath::Coop { cm: 16 }),
            GemmKernel::Tiled(GemmPath::Coop { cm: 8 }),
        ] {
            assert_eq!(GemmKernel::parse(&k.name()), Some(k));
        }
        assert_eq!(GemmKernel::parse("twin16"), None);
        for k in [AttentionKernel::Rows, AttentionKernel::Flash { split: 0 }, AttentionKernel::Flash { split: 4 }] {
            assert_eq!(AttentionKernel::parse(&k.name()), Some(k));
        }
        assert_eq!(AttentionKernel::parse("flash3"), None);
    }
}
