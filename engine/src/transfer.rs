//! Data between the host and the device: tensors created (activations zero-filled, weights with
//! their rows padded to 8 elements so kernels read aligned 8-element chunks), written, and read
//! back through staging buffers; buffer sizes checked against the adapter's limits first.

use crate::counters::Counters;
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::quant::{quantize, scales_per_row, Quantized};
use crate::tensor::{DType, RangeCounts, Tensor};
use std::sync::Arc;

/// Rows for [`Engine::write_weight_rows`].
#[derive(Clone, Copy, Debug)]
pub enum WeightRows<'a> {
    /// f32 values, converted to the weight's dtype.
    F32(&'a [f32]),
    /// Little-endian bytes already in the weight's dtype.
    Bytes(&'a [u8]),
    /// A quantized weight's rows: packed integers (unpadded rows) and their scales
    /// (`crate::quant`).
    Quantized { data: &'a [u8], scales: &'a [f32] },
}

/// `data`'s rows of `cols` values, each zero-padded to `stride` values (the weights' row layout).
fn padded_rows<T: Copy + Default>(data: &[T], cols: usize, stride: usize) -> Vec<T> {
    if cols == stride {
        return data.to_vec();
    }
    let rows = data.len() / cols.max(1);
    let mut padded = vec![T::default(); rows * stride];
    for (dst, src) in padded.chunks_exact_mut(stride.max(1)).zip(data.chunks_exact(cols.max(1))) {
        dst[..cols].copy_from_slice(src);
    }
    padded
}

impl Engine {
    /// Whether a tensor of `shape` in `dtype` (rows padded to `row_stride` elements, or to the
    /// last dimension when `None`) fits in one buffer on this adapter, without creating it: the
    /// check a loader makes before converting a large weight on the host.
    pub fn check_fits(&self, name: &str, shape: &[usize], dtype: DType, row_stride: Option<usize>) -> Result<()> {
        let cols = shape.last().copied().unwrap_or(1);
        let rows: usize = shape[..shape.len().saturating_sub(1)].iter().product();
        let elements = (rows as u64).saturating_mul(row_stride.unwrap_or(cols) as u64);
        self.check_buffer_size(name, elements.saturating_mul(dtype.bits() as u64).div_ceil(8))
    }

    fn check_buffer_size(&self, name: &str, bytes: u64) -> Result<()> {
        let size = bytes.max(16).div_ceil(16).saturating_mul(16);
        if size > self.gpu.limits.max_buffer_size {
            return Err(Error::Limit(format!(
                "tensor `{name}` needs {size} bytes but this adapter's max_buffer_size is {}; use a narrower \
                 dtype (bf16/f16), a smaller model, or an adapter with larger limits",
                self.gpu.limits.max_buffer_size
            )));
        }
        Ok(())
    }

    fn buffer(&self, name: &str, bytes: u64) -> Result<wgpu::Buffer> {
        self.check_device()?;
        self.check_buffer_size(name, bytes)?;
        // Round up to 16 bytes: kernels read weights as vec4.
        let size = bytes.max(16).div_ceil(16) * 16;
        // Out of memory is an error naming the tensor, not wgpu's default panic.
        let scope = self.gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let buffer = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(name),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        if let Some(err) = pollster::block_on(scope.pop()) {
            return Err(Error::Limit(format!(
                "the adapter is out of memory creating tensor `{name}` ({size} bytes): {err}; the weights and \
                 activations do not fit this adapter's memory (use a narrower dtype, a smaller model or a larger GPU)"
            )));
        }
        Counters::add(&self.counters.buffers);
        Ok(buffer)
    }

    fn tensor_in(&self, name: &str, shape: &[usize], dtype: DType, row_stride: usize) -> Result<Tensor> {
        let rows: usize = shape[..shape.len().saturating_sub(1)].iter().product();
        let bytes = (rows as u64).saturating_mul(row_stride as u64).saturating_mul(dtype.bits() as u64).div_ceil(8);
        Ok(Tensor {
            buffer: self.buffer(name, bytes)?,
            name: name.into(),
            shape: shape.to_vec(),
            dtype,
            offset: 0,
            row_stride,
            weight: false,
            range: None,
            scales: None,
        })
    }

    /// A weight's buffer (and a quantized weight's scale buffer, zero-filled).
    fn weight_tensor(&self, name: &str, shape: &[usize], dtype: DType, row_stride: usize) -> Result<Tensor> {
        let range = Some(Arc::new(RangeCounts::default()));
        let t = self.tensor_in(name, shape, dtype, row_stride)?;
        let scales = if dtype.is_quantized() {
            let count = t.rows() * scales_per_row(dtype, row_stride, name)?;
            Some(self.buffer(&format!("{name} scales"), count as u64 * 4)?)
        } else {
            None
        };
        Ok(Tensor { weight: true, range, scales, ..t })
    }

    /// The row stride of a `cols`-wide weight: padded to 8 values (the kernels read 8-value
    /// chunks). An int4 row, a whole number of groups of 32 or more, needs no padding, which
    /// keeps its groups aligned with the scale index the kernels compute.
    fn weight_stride(cols: usize) -> usize {
        cols.div_ceil(8) * 8
    }

    /// Count a weight's values against f16's range as they are uploaded, where a GEMM path with
    /// f16 operands exists on this device (elsewhere nobody asks, and the pass is skipped).
    fn count_range(&self, t: &Tensor, bytes: &[u8]) {
        if let (Some(r), true) = (&t.range, self.caps.f16 || self.caps.coop_f16.is_some()) {
            r.count_bytes(t.dtype, bytes);
            if t.dtype != DType::F16 {
                self.weight_range.count_bytes(t.dtype, bytes);
            }
        }
    }

    /// Every f32 and bf16 weight value uploaded so far against f16's range (counted where the
    /// device has an f16 GEMM path; all zero elsewhere): what the f16 paths would do to them.
    pub fn weights_f16_range(&self) -> crate::tensor::F16Range {
        self.weight_range.snapshot()
    }

    /// A zero-filled f32 activation tensor.
    pub fn zeros(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let cols = shape.last().copied().unwrap_or(1);
        self.tensor_in(name, shape, DType::F32, cols)
    }

    /// An f32 tensor holding `data`.
    pub fn upload(&self, name: &str, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        let t = self.zeros(name, shape)?;
        self.write(&t, data)?;
        Ok(t)
    }

    /// An f32 model parameter (a norm weight, a bias, a learned table): like `upload`, but
    /// counted as weights read by the graphs that bind it.
    pub fn upload_parameter(&self, name: &str, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        Ok(Tensor { weight: true, ..self.upload(name, shape, data)? })
    }

    /// A u32 tensor (indices, key ranges, masks).
    pub fn upload_u32(&self, name: &str, data: &[u32]) -> Result<Tensor> {
        let t = self.tensor_in(name, &[data.len()], DType::U32, data.len())?;
        self.gpu.queue.write_buffer(&t.buffer, 0, bytemuck::cast_slice(data));
        Ok(t)
    }

    /// A weight matrix (rows × cols, row-major, e.g. PyTorch (out, in)) stored in `dtype`, each row
    /// zero-padded to a multiple of 8 elements so kernels read it in aligned 8-element chunks.
    pub fn upload_weight(&self, name: &str, shape: &[usize], dtype: DType, data: &[f32]) -> Result<Tensor> {
        self.upload_weight_counted(name, shape, dtype, data, true)
    }

    /// [`Self::upload_weight`]; `in_totals`: whether its values join `weights_f16_range` (not for
    /// the tuner's random weights).
    pub(crate) fn upload_weight_counted(
        &self,
        name: &str,
        shape: &[usize],
        dtype: DType,
        data: &[f32],
        in_totals: bool,
    ) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if data.len() != n {
            return Err(Error::Shape(format!("weight `{name}`: {} values for shape {shape:?}", data.len())));
        }
        if dtype == DType::U32 {
            return Err(Error::Shape(format!("weight `{name}`: u32 is not a weight dtype")));
        }
        let cols = shape.last().copied().unwrap_or(1);
        if dtype.is_quantized() {
            // Quantized on the host (round to nearest), then uploaded as a converted file's are.
            let q = quantize(dtype, data, n / cols.max(1), cols, name)?;
            return self.upload_quantized_counted(name, shape, dtype, (&q.data, &q.scales), in_totals);
        }
        let stride = Self::weight_stride(cols);
        let t = self.weight_tensor(name, shape, dtype, stride)?;
        let bytes = dtype.encode(&padded_rows(data, cols, stride));
        if in_totals {
            self.count_range(&t, &bytes);
        } else if let Some(r) = &t.range {
            r.count_bytes(t.dtype, &bytes);
        }
        self.gpu.queue.write_buffer(&t.buffer, 0, &bytes);
        Ok(t)
    }

    /// A quantized weight of `shape` from its integers (rows of packed values, `crate::quant`'s
    /// layout) and scales, as a converted file stores them, after checking them against the shape.
    pub fn upload_quantized(
        &self,
        name: &str,
        shape: &[usize],
        dtype: DType,
        data: &[u8],
        scales: &[f32],
    ) -> Result<Tensor> {
        self.upload_quantized_counted(name, shape, dtype, (data, scales), true)
    }

    /// [`Self::upload_quantized`]; `in_totals` as for `upload_weight_counted`.
    fn upload_quantized_counted(
        &self,
        name: &str,
        shape: &[usize],
        dtype: DType,
        (data, scales): (&[u8], &[f32]),
        in_totals: bool,
    ) -> Result<Tensor> {
        let t = self.weight_arena(name, shape, dtype)?;
        // The whole matrix (a row write accepts any number of whole rows).
        Quantized::check(dtype, t.rows(), t.cols(), data, scales, name)?;
        if let Some(r) = t.range.as_ref().filter(|_| !in_totals) {
            // The tuner's weights: counted for its own f16 decision, not in the model's totals.
            r.count_scales(dtype, scales);
        }
        self.write_quantized_rows(&t, 0, data, scales, in_totals)?;
        Ok(t)
    }

    /// A zero-filled weight matrix (rows × cols in `dtype`, rows padded as `upload_weight` pads
    /// them) that several layers fill with [`Self::write_weight_rows`]: stacked layers of
    /// different blocks in one buffer, so one (batched) GEMM computes them all.
    pub fn weight_arena(&self, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        if dtype == DType::U32 {
            return Err(Error::Shape(format!("weight `{name}`: u32 is not a weight dtype")));
        }
        let cols = shape.last().copied().unwrap_or(1);
        self.weight_tensor(name, shape, dtype, Self::weight_stride(cols))
    }

    /// Rows `row0..` of a quantized weight: integers (unpadded rows) and scales, checked.
    fn write_quantized_rows(&self, t: &Tensor, row0: usize, data: &[u8], scales: &[f32], count: bool) -> Result<()> {
        let (cols, stride) = (t.cols(), t.row_stride);
        let row_bytes = t.dtype.bytes_for(cols).max(1);
        let rows = data.len() / row_bytes;
        Quantized::check(t.dtype, rows, cols, data, scales, &t.name)?;
        if !t.offset.is_multiple_of(stride) || row0 + rows > t.rows() {
            return Err(Error::Shape(format!("writing {rows} quantized rows as rows {row0}.. of `{}`", t.name)));
        }
        let first = t.offset / stride + row0;
        let spr = scales_per_row(t.dtype, stride, &t.name)?;
        let stride_bytes = t.dtype.bytes_for(stride);
        let bytes = padded_rows(data, row_bytes, stride_bytes);
        let buffer = t.scales.as_ref().ok_or_else(|| Error::Shape(format!("`{}` has no scale buffer", t.name)))?;
        self.gpu.queue.write_buffer(&t.buffer, (first * stride_bytes) as u64, &bytes);
        self.gpu.queue.write_buffer(buffer, (first * spr * 4) as u64, bytemuck::cast_slice(scales));
        if count {
            if let (Some(r), true) = (&t.range, self.caps.f16 || self.caps.coop_f16.is_some()) {
                r.count_scales(t.dtype, scales);
                self.weight_range.count_scales(t.dtype, scales);
            }
        }
        Ok(())
    }

    /// Write rows `row0..` of a weight made by [`Self::weight_arena`] (or `upload_weight`): `data`
    /// holds whole rows of `t`'s width, as f32 values converted to its dtype, or (`bytes`) already
    /// in it.
    pub fn write_weight_rows(&self, t: &Tensor, row0: usize, data: WeightRows) -> Result<()> {
        self.health.check(&self.gpu.device, false)?;
        if t.dtype.is_quantized() && t.weight {
            return match data {
                WeightRows::Quantized { data, scales } => self.write_quantized_rows(t, row0, data, scales, true),
                WeightRows::F32(v) => {
                    let q = quantize(t.dtype, v, v.len() / t.cols().max(1), t.cols(), &t.name)?;
                    self.write_quantized_rows(t, row0, &q.data, &q.scales, true)
                }
                WeightRows::Bytes(_) => Err(Error::Shape(format!(
                    "weight `{}` is {}: write its integers and scales (WeightRows::Quantized)",
                    t.name,
                    t.dtype.name()
                ))),
            };
        }
        let (cols, stride, eb) = (t.cols(), t.row_stride, t.dtype.bytes_for(1));
        let (values, bytes) = match data {
            WeightRows::F32(v) => (v.len(), t.dtype.encode(&padded_rows(v, cols, stride))),
            WeightRows::Bytes(b) => (b.len() / eb.max(1), padded_rows(b, cols * eb, stride * eb)),
            WeightRows::Quantized { .. } => {
                return Err(Error::Shape(format!("weight `{}` is {}, not quantized", t.name, t.dtype.name())))
            }
        };
        let rows = values / cols.max(1);
        if !t.weight || t.dtype == DType::U32 || values != rows * cols || row0 + rows > t.rows() {
            return Err(Error::Shape(format!(
                "writing {values} values as rows {row0}.. of weight `{}` {:?}",
                t.name, t.shape
            )));
        }
        let at = ((t.offset + row0 * stride) * eb) as u64;
        self.count_range(t, &bytes);
        self.gpu.queue.write_buffer(&t.buffer, at, &bytes);
        Ok(())
    }

    /// Wait until every queued upload has reached the device (uploads are otherwise flushed by
    /// the next submit); for honest load timings.
    pub fn finish_uploads(&self) -> Result<()> {
        self.check_device()?;
        self.gpu.queue.submit([]);
        self.gpu
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for uploads: {e}")))?;
        self.check_device()
    }

    /// A weight whose bytes are already in `dtype` (little-endian, row-major, as safetensors stores
    /// them): copied to the GPU as they are, with no conversion. Rows are padded to 8 columns only
    /// when the width needs it, so the usual case is one straight copy from the memory map.
    pub fn upload_weight_bytes(&self, name: &str, shape: &[usize], dtype: DType, bytes: &[u8]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if dtype == DType::U32 || dtype.is_quantized() {
            return Err(Error::Shape(format!(
                "weight `{name}`: {} weights upload with their scales (upload_quantized)",
                dtype.name()
            )));
        }
        if bytes.len() != n * dtype.bytes_for(1) {
            return Err(Error::Shape(format!(
                "weight `{name}`: {} bytes for shape {shape:?} in {dtype:?} ({} expected)",
                bytes.len(),
                n * dtype.bytes_for(1)
            )));
        }
        let cols = shape.last().copied().unwrap_or(1);
        let stride = Self::weight_stride(cols);
        let t = self.weight_tensor(name, shape, dtype, stride)?;
        self.count_range(&t, bytes);
        if stride == cols {
            self.gpu.queue.write_buffer(&t.buffer, 0, bytes);
        } else {
            let padded = padded_rows(bytes, cols * dtype.bytes_for(1), stride * dtype.bytes_for(1));
            self.gpu.queue.write_buffer(&t.buffer, 0, &padded);
        }
        Ok(t)
    }

    /// Overwrite an f32 tensor (or view) with `data` (rows × cols values).
    pub fn write(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        self.health.check(&self.gpu.device, false)?;
        t.expect_dtype(DType::F32, "write")?;
        if data.len() != t.len() {
            return Err(Error::Shape(format!(
                "writing {} values into `{}` of shape {:?} ({} values)",
                data.len(),
                t.name,
                t.shape,
                t.len()
            )));
        }
        if t.is_contiguous() {
            self.gpu.queue.write_buffer(&t.buffer, (t.offset * 4) as u64, bytemuck::cast_slice(data));
        } else {
            for (r, row) in data.chunks(t.cols().max(1)).enumerate() {
                let at = (t.offset + r * t.row_stride) * 4;
                self.gpu.queue.write_buffer(&t.buffer, at as u64, bytemuck::cast_slice(row));
            }
        }
        Ok(())
    }

    /// Overwrite a u32 tensor (indices, masks) with `data`.
    pub fn write_u32(&self, t: &Tensor, data: &[u32]) -> Result<()> {
        self.health.check(&self.gpu.device, false)?;
        t.expect_dtype(DType::U32, "write_u32")?;
        if data.len() != t.len() || !t.is_contiguous() {
            return Err(Error::Shape(format!(
                "writing {} indices into `{}` of shape {:?}",
                data.len(),
                t.name,
                t.shape
            )));
        }
        self.gpu.queue.write_buffer(&t.buffer, (t.offset * 4) as u64, bytemuck::cast_slice(data));
        Ok(())
    }

    /// Read an f32 tensor (or view) back, waiting for all submitted work. For tests and tools; a
    /// graph reads its outputs through persistent staging buffers instead.
    pub fn read(&self, t: &Tensor) -> Result<Vec<f32>> {
        self.check_device()?;
        t.expect_dtype(DType::F32, "read")?;
        if t.is_empty() {
            return Ok(Vec::new());
        }
        let start = (t.offset * 4) as u64;
        let size = (t.extent() * 4) as u64;
        let staging = staging_buffer(&self.gpu.device, &self.counters, &t.name, size);
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&t.buffer, start, &staging, 0, size);
        self.gpu.queue.submit([enc.finish()]);
        let raw = map_read(&self.gpu.device, &staging, size);
        // A loss during the copy shows as a failed map: say what happened.
        self.check_device()?;
        let raw = raw?;
        let all: &[f32] = bytemuck::cast_slice(&raw);
        let mut out = Vec::with_capacity(t.len());
        for r in 0..t.rows() {
            out.extend_from_slice(&all[r * t.row_stride..r * t.row_stride + t.cols()]);
        }
        Ok(out)
    }

    /// Fill an f32 tensor with NaN, so a kernel that skips an element is caught by the tests.
    pub fn poison(&self, t: &Tensor) -> Result<()> {
        self.write(t, &vec![f32::NAN; t.len()])
    }
}

/// A mappable buffer for reading `size` bytes back (at least 4, rounded up to 4), counted with
/// the engine's buffers. Shared by `Engine::read` and the graphs' output and timestamp readback.
pub(crate) fn staging_buffer(device: &wgpu::Device, counters: &Counters, name: &str, size: u64) -> wgpu::Buffer {
    Counters::add(&counters.buffers);
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(name),
        size: size.max(4).div_ceil(4) * 4,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Map `buffer` for reading, wait, copy out `size` bytes and unmap.
pub(crate) fn map_read(device: &wgpu::Device, buffer: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
    let (tx, rx) = std::sync::mpsc::channel();
    buffer.map_async(wgpu::MapMode::Read, 0..size, move |r| {
        let _ = tx.send(r);
    });
    device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| Error::Gpu(format!("waiting for readback: {e}")))?;
    rx.recv()
        .map_err(|_| Error::Gpu("readback callback never ran".into()))?
        .map_err(|e| Error::Gpu(format!("mapping a readback buffer: {e}")))?;
    let data =
        buffer.get_mapped_range(0..size).map_err(|e| Error::Gpu(format!("reading a mapped buffer: {e:?}")))?.to_vec();
    buffer.unmap();
    Ok(data)
}
