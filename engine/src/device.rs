//! Adapter selection and device creation.
//!
//! The engine asks for the adapter's *real* limits (not the WebGPU defaults) and only the optional
//! features it knows how to use. Every optional feature has a fallback, and `no_optional_features`
//! forces the fallbacks so they stay tested on hardware that has the features.

use crate::error::{Error, Result};
use crate::tuning::{Autotune, Environment, GemmChoice, ParamsBinding};

/// How to pick an adapter and its kernels. Unset fields fall back to the environment
/// ([`Environment`]: `WGPU_ADAPTER_NAME` and the `WORLDTOKENS_*` variables, read in one place
/// by [`DeviceOptions::with_environment`]; wgpu itself reads `WGPU_BACKEND` and
/// `WGPU_POWER_PREF`).
#[derive(Debug, Clone, Default)]
pub struct DeviceOptions {
    /// Backends to search, e.g. `wgpu::Backends::VULKAN`. `None`: `WGPU_BACKEND` or all backends.
    pub backends: Option<wgpu::Backends>,
    /// Case-insensitive substring of the adapter name, or `#N`: the adapter at index N of
    /// [`enumerate`]'s list (what `worldtokens devices` numbers; two GPUs of one model share a
    /// name). `None`: `WGPU_ADAPTER_NAME` if set.
    pub adapter_name: Option<String>,
    /// Pick a software (CPU) adapter such as lavapipe, llvmpipe or WARP.
    pub software: bool,
    /// Do not enable optional features (f16, subgroups, timestamps): exercises every fallback.
    pub no_optional_features: bool,
    /// Create shader modules without wgpu's runtime checks (index clamping, loop bounding) in debug
    /// builds too. Release builds always do (docs/DESIGN.md, "Release shaders"); this lets the
    /// tests, which are debug builds, run the shader path that users run.
    pub unchecked_shaders: bool,
    /// When kernels are measured on this adapter ([`Autotune`]). `None`: `WORLDTOKENS_TUNE`,
    /// else `Auto` (hardware adapters measure the shapes they meet, software ones keep the fixed
    /// table).
    pub autotune: Option<Autotune>,
    /// The folder whose `kernels/` subfolder caches the measured choices per adapter, driver and
    /// engine build (the CLI passes the built-in policy's cache folder). `None`: choices live only
    /// as long as the engine.
    pub tuning_cache: Option<std::path::PathBuf>,
    /// How kernels receive their parameters ([`ParamsBinding`]). `None`: `WORLDTOKENS_PARAMS`,
    /// else the adapter's default (inlined on llvmpipe, a uniform binding elsewhere).
    pub params: Option<ParamsBinding>,
    /// The GEMM path for every shape, untuned ([`GemmChoice`]). `None`: `WORLDTOKENS_GEMM`, else
    /// the fixed table or the tuner per shape.
    pub gemm: Option<GemmChoice>,
}

impl DeviceOptions {
    /// These options with every unset field that has an environment variable filled from it
    /// (an error for a variable with a value it does not take). The engine calls this once, in
    /// `Engine::new`; nothing else in the library reads the environment.
    pub fn with_environment(&self) -> Result<DeviceOptions> {
        let env = Environment::read()?;
        Ok(DeviceOptions {
            adapter_name: self.adapter_name.clone().or(env.adapter_name),
            autotune: self.autotune.or(env.autotune),
            params: self.params.or(env.params),
            gemm: self.gemm.or(env.gemm),
            ..self.clone()
        })
    }
}

/// Optional features the engine can use when the adapter has them. Cooperative matrices are used
/// only by the tiled GEMM's cooperative path (`tuning::GemmPath::Coop`), and only when the adapter
/// also lists an f16 × f16 → f32 configuration (`Caps::coop_f16`).
pub const OPTIONAL_FEATURES: wgpu::Features = wgpu::Features::SHADER_F16
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES)
    .union(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX);

/// An open device with what the engine learned about its adapter.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    /// Features enabled on the device (a subset of the adapter's).
    pub features: wgpu::Features,
    /// Features the adapter has, enabled or not (for reporting).
    pub adapter_features: wgpu::Features,
    pub limits: wgpu::Limits,
    /// The cooperative matrix configurations the adapter lists (empty without
    /// `EXPERIMENTAL_COOPERATIVE_MATRIX`), whether or not the feature was enabled.
    pub coop_matrix: Vec<wgpu::CooperativeMatrixProperties>,
}

fn instance(backends: Option<wgpu::Backends>) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if let Some(b) = backends {
        desc.backends = b;
    }
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu can see on the selected backends.
pub fn enumerate(backends: Option<wgpu::Backends>) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance(backends).enumerate_adapters(wgpu::Backends::all()))
}

fn type_rank(t: wgpu::DeviceType, software: bool) -> u32 {
    use wgpu::DeviceType::*;
    if software {
        return if t == Cpu { 0 } else { 9 };
    }
    match t {
        DiscreteGpu => 0,
        IntegratedGpu => 1,
        VirtualGpu => 2,
        Other => 3,
        Cpu => 4,
    }
}

/// The adapter the engine would pick for these options (unset fields from the environment), without
/// opening it.
pub fn select_adapter(opts: &DeviceOptions) -> Result<wgpu::Adapter> {
    pick_adapter(&opts.with_environment()?)
}

/// Which of `adapters` (`enumerate(opts.backends)`'s list) [`select_adapter`] picks, by index
/// (`devices` marks it: two GPUs of one model look alike).
pub fn selected_index(adapters: &[wgpu::Adapter], opts: &DeviceOptions) -> Result<usize> {
    pick_index(adapters, &opts.with_environment()?)
}

/// [`select_adapter`] for options whose environment is already applied.
fn pick_adapter(opts: &DeviceOptions) -> Result<wgpu::Adapter> {
    let mut adapters = enumerate(opts.backends);
    let i = pick_index(&adapters, opts)?;
    Ok(adapters.swap_remove(i))
}

fn pick_index(adapters: &[wgpu::Adapter], opts: &DeviceOptions) -> Result<usize> {
    let seen: Vec<String> = adapters
        .iter()
        .enumerate()
        .map(|(n, a)| {
            let i = a.get_info();
            format!("#{n} {} ({:?}, {:?})", i.name, i.backend, i.device_type)
        })
        .collect();
    let seen = if seen.is_empty() { "none".to_string() } else { seen.join("; ") };
    // `#N`: that adapter, whatever its name.
    if let Some(n) = opts.adapter_name.as_deref().and_then(|s| s.strip_prefix('#')) {
        let i: usize = n.trim().parse().map_err(|_| {
            Error::NoAdapter(format!("`#{n}` is not an adapter index (#0, #1, …); adapters found: {seen}"))
        })?;
        let a = adapters
            .get(i)
            .ok_or_else(|| Error::NoAdapter(format!("there is no adapter #{i}; adapters found: {seen}")))?;
        if opts.software && a.get_info().device_type != wgpu::DeviceType::Cpu {
            return Err(Error::NoAdapter(format!("adapter #{i} is not a software adapter; adapters found: {seen}")));
        }
        return Ok(i);
    }
    let name = opts.adapter_name.clone().map(|s| s.to_lowercase());
    let mut candidates: Vec<usize> = (0..adapters.len())
        .filter(|&k| {
            let info = adapters[k].get_info();
            let name_ok = name.as_ref().is_none_or(|n| info.name.to_lowercase().contains(n));
            let type_ok = !opts.software || info.device_type == wgpu::DeviceType::Cpu;
            name_ok && type_ok
        })
        .collect();
    // Prefer the native APIs over GL for the same kind of device (llvmpipe appears as both
    // lavapipe on Vulkan and llvmpipe on GL). The sort is stable: among equals, the first listed.
    let backend_rank = |b: wgpu::Backend| u32::from(b == wgpu::Backend::Gl);
    candidates.sort_by_key(|&k| {
        let i = adapters[k].get_info();
        (type_rank(i.device_type, opts.software), backend_rank(i.backend))
    });
    candidates.first().copied().ok_or_else(|| {
        let wanted = match (&name, opts.software) {
            (Some(n), true) => format!("a software adapter whose name contains `{n}`"),
            (Some(n), false) => format!("an adapter whose name contains `{n}`"),
            (None, true) => "a software (CPU) adapter".to_string(),
            (None, false) => "any adapter".to_string(),
        };
        Error::NoAdapter(format!(
            "wanted {wanted}; adapters found: {seen}. On Debian/Ubuntu install the software Vulkan \
             driver with `apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1` \
             and select it with WGPU_BACKEND=vulkan \
             VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"
        ))
    })
}

impl Gpu {
    /// Select an adapter and open a device with its real limits (unset options from the
    /// environment).
    pub fn new(opts: &DeviceOptions) -> Result<Gpu> {
        Gpu::open(&opts.with_environment()?)
    }

    /// [`Gpu::new`] for options whose environment is already applied (`Engine::new`).
    pub(crate) fn open(opts: &DeviceOptions) -> Result<Gpu> {
        let adapter = pick_adapter(opts)?;
        let info = adapter.get_info();
        let adapter_features = adapter.features();
        let features =
            if opts.no_optional_features { wgpu::Features::empty() } else { adapter_features & OPTIONAL_FEATURES };
        let limits = adapter.limits();
        let coop_matrix = if adapter_features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
            adapter.cooperative_matrix_properties()
        } else {
            Vec::new()
        };
        // wgpu refuses an EXPERIMENTAL_* feature unless the experimental token is enabled, so it is
        // enabled exactly when one is requested (only cooperative matrices, and only when the
        // adapter has them).
        let experimental_features = if features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
            // SAFETY: the token's contract is that experimental APIs may have bugs that cause
            // undefined behaviour when used incorrectly. The engine's only experimental feature is
            // cooperative matrices, used by one kernel (shaders/gemm_tiled.wgsl, COOP = 1) that is
            // dispatched only when the adapter lists the configuration it uses
            // (`Caps::coop_f16`), whose every cooperative load and store addresses a fixed-size
            // workgroup array at offsets in bounds by construction (16-byte aligned, as Vulkan
            // requires), whose cooperative operations run in workgroup-uniform control flow (naga
            // checks it) with subgroup-uniform operands, and which naga validates with the
            // COOPERATIVE_MATRIX capability like every other module. Other kernels do not use
            // the feature, and naga switches a SPIR-V module to the Vulkan memory model only when
            // it uses cooperative types, so their code is unchanged. The one known defect is in
            // that kernel's module: naga 30 does not mark its workgroup accesses non-private
            // under the Vulkan memory model (gfx-rs/wgpu#8805), so the ordering its barriers give
            // the staged tiles rests on drivers treating workgroup memory as coherent, as they do
            // under the GLSL450 model; it is a wrong-result risk confined to that path (and
            // checked by engine/tests/gemm_tiled.rs on such adapters), not a memory-safety one:
            // every access stays inside its array.
            unsafe { wgpu::ExperimentalFeatures::enabled() }
        } else {
            wgpu::ExperimentalFeatures::disabled()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("worldtokens"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features,
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device(format!("{} ({:?}): {e}", info.name, info.backend)))?;
        Ok(Gpu { device, queue, info, features, adapter_features, limits, coop_matrix })
    }

    pub fn has(&self, f: wgpu::Features) -> bool {
        self.features.contains(f)
    }

    /// The largest square size (16 or 8) of an f16 × f16 → f32 cooperative matrix configuration
    /// (M = N = K, no saturation) the device may use: the feature must be enabled, and the tiled
    /// GEMM's cooperative path also needs f16 and subgroups (for `subgroup_id`). None otherwise.
    pub fn coop_f16_size(&self) -> Option<u32> {
        let needed =
            wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX | wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        if !self.has(needed) {
            return None;
        }
        coop_f16_size(&self.coop_matrix)
    }

    /// One line naming the adapter, backend and driver, for reports.
    pub fn describe(&self) -> String {
        let i = &self.info;
        format!("{} ({:?}, {:?}, driver {} {})", i.name, i.backend, i.device_type, i.driver, i.driver_info)
    }
}

/// The largest square f16 × f16 → f32 configuration in `props` (16 before 8), if any.
pub fn coop_f16_size(props: &[wgpu::CooperativeMatrixProperties]) -> Option<u32> {
    use wgpu::CooperativeScalarType::{F16, F32};
    [16, 8].into_iter().find(|&s| {
        props.iter().any(|p| {
            (p.m_size, p.n_size, p.k_size) == (s, s, s)
                && p.ab_type == F16
                && p.cr_type == F32
                && !p.saturating_accumulation
        })
    })
}
