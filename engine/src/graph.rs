//! Recorded graphs: the ordered dispatches of a computation with their bind groups and
//! parameters, built once and replayed with one command encoder, one compute pass (one per timed
//! region where the adapter cannot time inside a pass) and one submit. Replay creates nothing:
//! pipelines come from the engine's cache, bind groups and the parameter arena are made at build,
//! and outputs are copied into persistent staging buffers in the same submit.

use crate::counters::Counters;
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::health::Health;
use crate::shader::KernelKey;
use crate::tensor::Tensor;
use crate::transfer::{map_read, staging_buffer};
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

/// One storage binding: a window of a buffer no larger than the adapter's binding limit, and the
/// element offset of the tensor inside that window (what the kernel's parameters must use).
#[derive(Clone, Debug)]
pub struct View {
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) window: (u64, u64),
    /// Offset of the tensor's first element inside the bound window, in elements.
    pub off: u32,
    /// Row stride in elements.
    pub stride: u32,
    /// Bytes the tensor spans when it is a model parameter, else 0 (for `GraphStats`).
    pub(crate) weight_bytes: u64,
}

struct Step {
    key: KernelKey,
    label: String,
    params: Vec<u8>,
    bindings: Vec<(u32, View)>,
    grid: [u32; 3],
}

/// Records dispatches; `finish` turns them into a replayable [`Graph`].
pub struct Recorder<'e> {
    pub(crate) engine: &'e Engine,
    steps: Vec<Step>,
    /// (name, first step) of each timed region, in order.
    regions: Vec<(String, usize)>,
    outputs: Vec<Tensor>,
    /// Scratch tensors by shape (see `scratch`).
    scratch: HashMap<Vec<usize>, Tensor>,
}

// Defined here, beside the recorder, so that graphs depend on the engine and not the reverse.
impl Engine {
    /// Start recording a graph.
    pub fn recorder(&self) -> Recorder<'_> {
        Recorder { engine: self, steps: Vec::new(), regions: Vec::new(), outputs: Vec::new(), scratch: HashMap::new() }
    }
}

impl<'e> Recorder<'e> {
    pub fn engine(&self) -> &'e Engine {
        self.engine
    }

    /// Start a named region; it lasts until the next region starts. Regions are timed with GPU
    /// timestamps where the adapter has them.
    pub fn region(&mut self, name: &str) {
        self.regions.push((name.to_string(), self.steps.len()));
    }

    /// An f32 tensor of `shape` for an intermediate that the very next dispatch consumes (a
    /// launcher splitting a fused operation in two): one per shape per graph, reused, since a
    /// graph's dispatches run in order, each behind the one before.
    pub(crate) fn scratch(&mut self, shape: &[usize]) -> Result<Tensor> {
        if let Some(t) = self.scratch.get(shape) {
            return Ok(t.clone());
        }
        let t = self.engine.zeros(&format!("scratch {shape:?}"), shape)?;
        self.scratch.insert(shape.to_vec(), t.clone());
        Ok(t)
    }

    /// Mark a tensor to be read back after every run; returns its index in `RunReport::outputs`.
    pub fn output(&mut self, t: &Tensor) -> Result<usize> {
        t.expect_dtype(crate::tensor::DType::F32, "graph output")?;
        self.outputs.push(t.clone());
        Ok(self.outputs.len() - 1)
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The binding window of `t`: the whole buffer when it fits in one binding, otherwise an
    /// aligned window around the tensor; an error naming the tensor when even that is too large.
    pub fn view(&self, t: &Tensor) -> Result<View> {
        let limits = self.engine.limits();
        let max = limits.max_storage_buffer_binding_size;
        let align = limits.min_storage_buffer_offset_alignment as u64;
        // Bits per element: int4 weights hold two per byte (their offsets are multiples of 8).
        let bits = t.dtype.bits() as u64;
        let size = t.buffer.size();
        let start = t.offset as u64 * bits / 8;
        let end = ((t.offset + t.extent()) as u64 * bits).div_ceil(8).div_ceil(16) * 16;
        let (w0, w1) = if size <= max {
            (0, size)
        } else {
            let w0 = start - start % align;
            (w0, size.min(w0 + max - max % 16))
        };
        if end.min(size) > w1 || end - w0 > max {
            return Err(Error::BindingTooLarge { tensor: t.name.to_string(), bytes: end - w0, limit: max });
        }
        let off = (start - w0) * 8 / bits;
        let to_u32 = |v: u64, what: &str| {
            u32::try_from(v).map_err(|_| Error::Limit(format!("tensor `{}`: {what} {v} exceeds 32 bits", t.name)))
        };
        Ok(View {
            buffer: t.buffer.clone(),
            window: (w0, w1 - w0),
            off: to_u32(off, "element offset")?,
            stride: to_u32(t.row_stride as u64, "row stride")?,
            weight_bytes: if t.weight { t.dtype.bytes_for(t.extent()) as u64 } else { 0 },
        })
    }

    /// Append one dispatch. `params` is the kernel's uniform struct; `bindings` pairs binding
    /// numbers with views (binding 0 is the parameters).
    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        key: KernelKey,
        label: &str,
        params: &P,
        bindings: Vec<(u32, View)>,
        grid: [u32; 3],
    ) -> Result<()> {
        let max = self.engine.limits().max_compute_workgroups_per_dimension;
        if grid.iter().any(|&g| g > max) {
            return Err(Error::Limit(format!(
                "`{label}` needs a dispatch grid of {grid:?} workgroups; this adapter allows {max} per dimension"
            )));
        }
        if grid.contains(&0) {
            return Ok(()); // nothing to do (an empty tensor)
        }
        self.steps.push(Step {
            key,
            label: label.to_string(),
            params: bytemuck::bytes_of(params).to_vec(),
            bindings,
            grid,
        });
        Ok(())
    }

    /// Compile what is missing and build every bind group: after this, running creates nothing.
    pub fn finish(self) -> Result<Graph> {
        let engine = self.engine;
        engine.check_device()?;
        let device = &engine.gpu.device;
        let counters = &engine.counters;
        let slot = engine.limits().min_uniform_buffer_offset_alignment.max(256) as u64;
        // Identical parameters share an arena slot, and identical (kernel, slot, bindings) share a
        // bind group, so a graph that repeats a dispatch re-binds nothing between the repeats.
        let mut slots: HashMap<&[u8], u64> = HashMap::new();
        let step_slot: Vec<u64> = self
            .steps
            .iter()
            .map(|s| {
                let next = slots.len() as u64;
                *slots.entry(&s.params[..]).or_insert(next)
            })
            .collect();
        let arena_size = (slots.len() as u64).max(1) * slot;
        let arena = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("graph parameters"),
            size: arena_size,
            // Uniform, or read-only storage where the engine binds parameters so (llvmpipe).
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Counters::add(&counters.buffers);
        let mut bytes = vec![0u8; arena_size as usize];
        for (params, &i) in &slots {
            let at = (i * slot) as usize;
            bytes[at..at + params.len()].copy_from_slice(params);
        }
        engine.gpu.queue.write_buffer(&arena, 0, &bytes);

        type GroupKey<'s> = (&'s KernelKey, u64, Vec<(u32, wgpu::Buffer, (u64, u64))>);
        // wgpu::Buffer has interior mutability, but its Hash and Eq are by resource identity,
        // which never changes, so it is a sound key.
        #[allow(clippy::mutable_key_type)]
        let mut groups: HashMap<GroupKey, usize> = HashMap::new();
        let mut bind_groups: Vec<wgpu::BindGroup> = Vec::new();
        let mut steps = Vec::with_capacity(self.steps.len());
        let weight_bytes = self.steps.iter().flat_map(|s| &s.bindings).map(|(_, v)| v.weight_bytes).sum();
        for (s, &si) in self.steps.iter().zip(&step_slot) {
            let (pipeline, binds_params) = engine.pipeline(&s.key, &s.params)?;
            let gkey: GroupKey =
                (&s.key, si, s.bindings.iter().map(|(b, v)| (*b, v.buffer.clone(), v.window)).collect());
            let group = match groups.get(&gkey) {
                Some(&g) => g,
                None => {
                    let layout = pipeline.get_bind_group_layout(0);
                    let mut entries = Vec::with_capacity(s.bindings.len() + 1);
                    if binds_params {
                        entries.push(wgpu::BindGroupEntry {
                            binding: 0,
                            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                buffer: &arena,
                                offset: si * slot,
                                size: wgpu::BufferSize::new(s.params.len() as u64),
                            }),
                        });
                    }
                    for (b, v) in &s.bindings {
                        entries.push(wgpu::BindGroupEntry {
                            binding: *b,
                            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                buffer: &v.buffer,
                                offset: v.window.0,
                                size: wgpu::BufferSize::new(v.window.1),
                            }),
                        });
                    }
                    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
                    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some(&s.label),
                        layout: &layout,
                        entries: &entries,
                    });
                    if let Some(err) = pollster::block_on(scope.pop()) {
                        return Err(Error::Gpu(format!("binding `{}` ({}): {err}", s.label, s.key)));
                    }
                    Counters::add(&counters.bind_groups);
                    bind_groups.push(bind_group);
                    groups.insert(gkey, bind_groups.len() - 1);
                    bind_groups.len() - 1
                }
            };
            steps.push(BuiltStep { pipeline, group, grid: s.grid, label: s.label.clone() });
        }

        let mut regions = self.regions;
        if regions.first().is_none_or(|r| r.1 != 0) {
            regions.insert(0, ("graph".to_string(), 0));
        }
        let timer = if engine.caps.timestamps {
            let count = 2 * regions.len() as u32;
            let query_set = device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("graph timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count,
            });
            let bytes = count as u64 * 8;
            let resolve = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp resolve"),
                size: bytes,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let staging = staging_buffer(device, counters, "timestamp readback", bytes);
            Counters::add(&counters.buffers);
            Some(Timer { query_set, resolve, staging, in_pass: engine.caps.timestamps_in_passes })
        } else {
            None
        };
        let outputs = self
            .outputs
            .iter()
            .map(|t| {
                let size = (t.extent() * 4) as u64;
                Output { tensor: t.clone(), staging: staging_buffer(device, counters, &t.name, size.div_ceil(4) * 4) }
            })
            .collect();
        Ok(Graph {
            device: device.clone(),
            queue: engine.gpu.queue.clone(),
            health: engine.health.clone(),
            steps,
            bind_groups,
            regions,
            timer,
            outputs,
            weight_bytes,
            _arena: arena,
        })
    }
}

struct BuiltStep {
    pipeline: wgpu::ComputePipeline,
    /// Index into `Graph::bind_groups`.
    group: usize,
    grid: [u32; 3],
    label: String,
}

struct Timer {
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    staging: wgpu::Buffer,
    in_pass: bool,
}

struct Output {
    tensor: Tensor,
    staging: wgpu::Buffer,
}

/// What one run measured and read back.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// CPU wall-clock from encoding to the end of readback, in milliseconds.
    pub wall_ms: f64,
    /// CPU time spent recording and finishing the command buffer (the engine's and wgpu's share of
    /// a replay, before the driver runs anything).
    pub encode_ms: f64,
    /// CPU time of the submit call itself.
    pub submit_ms: f64,
    /// GPU time per region in milliseconds (empty where the adapter has no timestamps).
    pub gpu_ms: Vec<(String, f64)>,
    /// The tensors marked with `Recorder::output`, in order, rows × cols values each.
    pub outputs: Vec<Vec<f32>>,
}

/// A built graph. Cheap to replay; holds its own handles so it can outlive the recorder.
pub struct Graph {
    device: wgpu::Device,
    queue: wgpu::Queue,
    /// The engine's record of a lost device and of uncaptured errors.
    health: Arc<Health>,
    steps: Vec<BuiltStep>,
    bind_groups: Vec<wgpu::BindGroup>,
    regions: Vec<(String, usize)>,
    timer: Option<Timer>,
    outputs: Vec<Output>,
    /// Bytes of model parameters the dispatches bind, summed over dispatches.
    weight_bytes: u64,
    _arena: wgpu::Buffer,
}

/// The shape of one replay: what a control step costs the driver and the memory system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GraphStats {
    pub dispatches: usize,
    /// One, or one per timed region where the adapter cannot write timestamps inside a pass.
    pub compute_passes: usize,
    pub submits: usize,
    /// Bytes of model parameters bound by the dispatches, each dispatch counted (a weight read
    /// in every flow step counts every time): the weight traffic of one replay, assuming each
    /// dispatch reads what it binds once.
    pub weight_bytes: u64,
}

impl Graph {
    pub fn stats(&self) -> GraphStats {
        let one_pass = self.timer.as_ref().is_none_or(|t| t.in_pass);
        GraphStats {
            dispatches: self.steps.len(),
            compute_passes: if one_pass { 1 } else { self.regions.len() },
            submits: 1,
            weight_bytes: self.weight_bytes,
        }
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Dispatch labels in order (for profiles and debugging).
    pub fn labels(&self) -> impl Iterator<Item = &str> {
        self.steps.iter().map(|s| s.label.as_str())
    }

    fn region_end(&self, r: usize) -> usize {
        self.regions.get(r + 1).map_or(self.steps.len(), |n| n.1)
    }

    /// Record region `r`'s dispatches, setting pipeline and bind group only when they change.
    fn dispatch(&self, pass: &mut wgpu::ComputePass, r: usize) {
        let mut last: Option<(&wgpu::ComputePipeline, usize)> = None;
        for s in &self.steps[self.regions[r].1..self.region_end(r)] {
            if last.is_none_or(|(p, _)| p != &s.pipeline) {
                pass.set_pipeline(&s.pipeline);
            }
            if last.is_none_or(|(_, g)| g != s.group) {
                pass.set_bind_group(0, &self.bind_groups[s.group], &[]);
            }
            last = Some((&s.pipeline, s.group));
            pass.dispatch_workgroups(s.grid[0], s.grid[1], s.grid[2]);
        }
    }

    /// Encode every dispatch into `enc`.
    fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        let timer = self.timer.as_ref();
        let one_pass = timer.is_none_or(|t| t.in_pass);
        if one_pass {
            let mut pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("graph"), timestamp_writes: None });
            for r in 0..self.regions.len() {
                if let Some(t) = timer {
                    pass.write_timestamp(&t.query_set, 2 * r as u32);
                }
                self.dispatch(&mut pass, r);
                if let Some(t) = timer {
                    pass.write_timestamp(&t.query_set, 2 * r as u32 + 1);
                }
            }
        } else {
            let t = timer.expect("timer present when not in one pass");
            for r in 0..self.regions.len() {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&self.regions[r].0),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &t.query_set,
                        beginning_of_pass_write_index: Some(2 * r as u32),
                        end_of_pass_write_index: Some(2 * r as u32 + 1),
                    }),
                });
                self.dispatch(&mut pass, r);
            }
        }
        if let Some(t) = timer {
            enc.resolve_query_set(&t.query_set, 0..2 * self.regions.len() as u32, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.staging, 0, t.staging.size());
        }
        for o in &self.outputs {
            let v = &o.tensor;
            let size = o.staging.size().min(v.buffer.size() - v.offset as u64 * 4);
            enc.copy_buffer_to_buffer(&v.buffer, v.offset as u64 * 4, &o.staging, 0, size);
        }
    }

    /// Replay the graph once: one encoder, one submit, then read back the outputs (and timestamps).
    pub fn run(&self) -> Result<RunReport> {
        self.health.check(&self.device, true)?;
        let t0 = Instant::now();
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("graph") });
        self.encode(&mut enc);
        let commands = enc.finish();
        let encode_ms = t0.elapsed().as_secs_f64() * 1e3;
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let t_submit = Instant::now();
        self.queue.submit([commands]);
        let submit_ms = t_submit.elapsed().as_secs_f64() * 1e3;
        if let Some(err) = pollster::block_on(scope.pop()) {
            self.health.check(&self.device, true)?;
            return Err(Error::Gpu(err.to_string()));
        }
        let mut outputs = Vec::with_capacity(self.outputs.len());
        for o in &self.outputs {
            let raw = map_read(&self.device, &o.staging, o.staging.size());
            // A device lost while the graph ran shows as a failed map: report the loss.
            self.health.check(&self.device, false)?;
            let raw = raw?;
            let all: &[f32] = bytemuck::cast_slice(&raw);
            let t = &o.tensor;
            let mut v = Vec::with_capacity(t.len());
            for r in 0..t.rows() {
                v.extend_from_slice(&all[r * t.row_stride..r * t.row_stride + t.cols()]);
            }
            outputs.push(v);
        }
        if self.outputs.is_empty() {
            self.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| Error::Gpu(format!("waiting for the graph: {e}")))?;
        }
        let mut gpu_ms = Vec::new();
        if let Some(t) = &self.timer {
            let raw = map_read(&self.device, &t.staging, t.staging.size());
            self.health.check(&self.device, false)?;
            let raw = raw?;
            let ticks: &[u64] = bytemuck::cast_slice(&raw);
            let period = self.queue.get_timestamp_period() as f64;
            for (r, (name, _)) in self.regions.iter().enumerate() {
                let dt = ticks[2 * r + 1].wrapping_sub(ticks[2 * r]) as f64 * period / 1e6;
                gpu_ms.push((name.clone(), dt));
            }
        }
        // Results read after a loss (or an uncaptured error) are not results.
        self.health.check(&self.device, false)?;
        Ok(RunReport { wall_ms: t0.elapsed().as_secs_f64() * 1e3, encode_ms, submit_ms, gpu_ms, outputs })
    }
}
