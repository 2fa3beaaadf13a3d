//! The engine: an open device, what the kernels may use on it and which kernels it runs, the
//! caches it owns (pipelines, kernel choices) and the counters that let tests assert that
//! replaying a graph creates nothing. Uploads and reads are in `upload`, the pipeline cache in
//! `pipelines`.

pub use crate::counters::CounterSnapshot;
pub(crate) use crate::counters::Counters;
pub(crate) use crate::health::Health;

use crate::device::{DeviceOptions, Gpu};
use crate::error::Result;
use crate::pipelines::{Compiler, PipelineCache};
use crate::shader::KernelKey;
use crate::tensor::{RangeCounts, Tensor};
use crate::tuning::{Autotune, Caps, ParamsBinding, Tuning};
use std::sync::{Arc, Mutex};

pub struct Engine {
    pub gpu: Gpu,
    pub caps: Caps,
    pub tuning: Tuning,
    /// Shader modules are created without runtime checks (release builds, or
    /// `DeviceOptions::unchecked_shaders`).
    pub unchecked_shaders: bool,
    pub(crate) counters: Arc<Counters>,
    pub(crate) health: Arc<Health>,
    pipelines: PipelineCache,
    pub(crate) choices: Mutex<crate::choices::Choices>,
    pub params: ParamsBinding,
    /// The f16 range counts of all weights (`weights_f16_range`).
    pub(crate) weight_range: RangeCounts,
}

impl Engine {
    pub fn new(opts: &DeviceOptions) -> Result<Engine> {
        let opts = &opts.with_environment()?;
        let gpu = Gpu::open(opts)?;
        let caps = Caps {
            subgroups: gpu.has(wgpu::Features::SUBGROUP),
            timestamps: gpu.has(wgpu::Features::TIMESTAMP_QUERY),
            timestamps_in_passes: gpu
                .has(wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES),
            f16: gpu.has(wgpu::Features::SHADER_F16),
            coop_f16: gpu.coop_f16_size(),
        };
        let tuning = Tuning::select(gpu.info.device_type, &caps, opts.gemm)?;
        let mode = opts.autotune.unwrap_or_default();
        // Measuring needs timestamps; by default only hardware adapters measure (software ones
        // keep the fixed table unless told to, or unless a cache file says otherwise).
        let can_measure = caps.timestamps
            && match mode {
                Autotune::Auto => gpu.info.device_type != wgpu::DeviceType::Cpu,
                Autotune::On | Autotune::Force => true,
                Autotune::Off => false,
            };
        let features =
            format!("f16={} subgroups={} coop_f16={:?} tuning={:?}", caps.f16, caps.subgroups, caps.coop_f16, tuning);
        let identity = crate::choices::identity(&gpu.info, &features);
        let choices = crate::choices::Choices::new(identity, mode, opts.tuning_cache.as_deref(), can_measure);
        let unchecked_shaders = opts.unchecked_shaders || !cfg!(debug_assertions);
        let params = opts.params.unwrap_or_else(|| ParamsBinding::default_for(&gpu.info));
        let health = Arc::new(Health::default());
        health.watch(&gpu.device);
        Ok(Engine {
            gpu,
            caps,
            tuning,
            unchecked_shaders,
            counters: Arc::new(Counters::default()),
            health,
            pipelines: PipelineCache::default(),
            choices: Mutex::new(choices),
            params,
            weight_range: RangeCounts::default(),
        })
    }

    /// An error if the device was lost (`Error::DeviceLost`) or reported an error outside any
    /// error scope since the last check; every operation of the engine and its graphs checks
    /// this first, so after a loss each call fails with that error instead of aborting.
    pub fn check_device(&self) -> Result<()> {
        self.health.check(&self.gpu.device, true)
    }

    /// Whether `t`'s whole buffer fits one storage binding on this adapter (so a kernel can reach
    /// any part of it from one binding: batched GEMMs over stacked weights need that).
    pub fn fits_one_binding(&self, t: &Tensor) -> bool {
        t.buffer.size() <= self.gpu.limits.max_storage_buffer_binding_size
    }

    pub fn counters(&self) -> CounterSnapshot {
        self.counters.snapshot()
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.gpu.limits
    }

    /// The compiled pipeline for a specialization and one dispatch's parameter block, compiling
    /// it on first use, and whether it reads the block from binding 0 (false: inlined).
    pub(crate) fn pipeline(&self, key: &KernelKey, params: &[u8]) -> Result<(wgpu::ComputePipeline, bool)> {
        let compiler = Compiler {
            device: &self.gpu.device,
            counters: &self.counters,
            health: &self.health,
            unchecked: self.unchecked_shaders,
        };
        self.pipelines.get(&compiler, self.params, key, params)
    }
}
