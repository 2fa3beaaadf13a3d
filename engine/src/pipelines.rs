//! The engine's pipeline cache: one compiled pipeline per specialization, its parameter block
//! bound (a uniform, or storage), and where parameters are inlined (`ParamsBinding::Inline`, the
//! kernels whose definition says so) one per (specialization, parameter block), the block a WGSL
//! constant. Compiling goes through an error scope, so a shader the device refuses is an error
//! naming the specialization, not wgpu's default panic.

use crate::counters::Counters;
use crate::error::{Error, Result};
use crate::health::Health;
use crate::shader::{KernelKey, ParamsDecl};
use crate::tuning::ParamsBinding;
use std::collections::HashMap;
use std::sync::Mutex;

/// A specialization and the parameter block inlined into it.
type InlinedKey = (KernelKey, Vec<u8>);

/// What compiling a pipeline needs of the engine.
pub(crate) struct Compiler<'a> {
    pub device: &'a wgpu::Device,
    pub counters: &'a Counters,
    pub health: &'a Health,
    /// Create shader modules without wgpu's runtime checks (`Engine::unchecked_shaders`).
    pub unchecked: bool,
}

#[derive(Default)]
pub(crate) struct PipelineCache {
    bound: Mutex<HashMap<KernelKey, wgpu::ComputePipeline>>,
    /// Pipelines with a parameter block inlined, by kernel and block; None where that block could
    /// not be inlined (the kernel's bound pipeline serves it).
    inlined: Mutex<HashMap<InlinedKey, Option<wgpu::ComputePipeline>>>,
}

impl PipelineCache {
    /// The compiled pipeline for a specialization and one dispatch's parameter block, compiling
    /// it on first use, and whether it reads the block from binding 0 (false: inlined).
    pub(crate) fn get(
        &self,
        c: &Compiler,
        binding: ParamsBinding,
        key: &KernelKey,
        params: &[u8],
    ) -> Result<(wgpu::ComputePipeline, bool)> {
        if binding == ParamsBinding::Inline && key.kernel.inline_params {
            let mut cache = self.inlined.lock().map_err(|_| poisoned())?;
            let entry = (key.clone(), params.to_vec());
            let inlined = match cache.get(&entry) {
                Some(p) => p.clone(),
                None => {
                    // A block the shader cannot take as a constant (no WGSL literal for a value, or
                    // its compiler folds the constant expressions and one overflows or divides by
                    // zero for these values) is bound.
                    let source = key.source_inlined(params)?;
                    let compiled = source.and_then(|s| compile(c, key, s).ok());
                    Counters::add(if compiled.is_some() { &c.counters.inlined } else { &c.counters.inline_refused });
                    cache.insert(entry, compiled.clone());
                    compiled
                }
            };
            if let Some(p) = inlined {
                return Ok((p, false));
            }
        }
        let mut cache = self.bound.lock().map_err(|_| poisoned())?;
        if let Some(p) = cache.get(key) {
            return Ok((p.clone(), true));
        }
        let decl = if binding == ParamsBinding::Uniform { ParamsDecl::Uniform } else { ParamsDecl::Storage };
        let source = key.source_with(decl)?;
        let pipeline = compile(c, key, source)?;
        cache.insert(key.clone(), pipeline.clone());
        Ok((pipeline, true))
    }
}

fn poisoned() -> Error {
    Error::Gpu("pipeline cache poisoned".into())
}

/// A compute pipeline of `source` (the specialization `key`'s text).
fn compile(c: &Compiler, key: &KernelKey, source: String) -> Result<wgpu::ComputePipeline> {
    c.health.check(c.device, false)?;
    let device = c.device;
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let desc =
        wgpu::ShaderModuleDescriptor { label: Some(key.shader), source: wgpu::ShaderSource::Wgsl(source.into()) };
    // Release builds drop the bounds-check clamps; the kernels clamp their own indices.
    let module = if c.unchecked {
        // SAFETY: every kernel clamps or guards its indices against the bound sizes; the tests
        // run every kernel both ways (checked, and unchecked through
        // `DeviceOptions::unchecked_shaders`).
        unsafe { device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked()) }
    } else {
        device.create_shader_module(desc)
    };
    Counters::add(&c.counters.shader_modules);
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(key.shader),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: wgpu::PipelineCompilationOptions::default(),
        cache: None,
    });
    if let Some(err) = pollster::block_on(scope.pop()) {
        return Err(Error::Shader { kernel: key.to_string(), message: err.to_string() });
    }
    Counters::add(&c.counters.pipelines);
    Ok(pipeline)
}
