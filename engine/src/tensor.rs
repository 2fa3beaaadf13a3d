//! Tensors: a shape, a storage dtype and a region of a GPU buffer.
//!
//! A tensor is viewed as rows × cols (cols = last dimension, contiguous; rows = the product of the
//! others) with a row stride, so slices of fused tensors (q/k/v columns of one projection, rows of a
//! batch) are views, not copies. Weights in f16/bf16 are packed two per `u32` and unpacked in the
//! shaders, so no `shader-f16` feature is required.

use crate::error::{Error, Result};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    BF16,
    /// Indices, ranges and masks.
    U32,
}

impl DType {
    pub fn bytes(self) -> usize {
        match self {
            DType::F16 | DType::BF16 => 2,
            DType::F32 | DType::U32 => 4,
        }
    }

    /// The `WDT` shader define for weight reads.
    pub fn wdt(self) -> Result<u32> {
        match self {
            DType::F32 => Ok(0),
            DType::F16 => Ok(1),
            DType::BF16 => Ok(2),
            DType::U32 => Err(Error::Shape("u32 tensors cannot be read as weights".into())),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            DType::U32 => "u32",
        }
    }

    pub fn parse(s: &str) -> Result<DType> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(DType::F32),
            "f16" | "float16" => Ok(DType::F16),
            "bf16" | "bfloat16" => Ok(DType::BF16),
            _ => Err(Error::Shape(format!("unknown dtype `{s}`; use f32, f16 or bf16"))),
        }
    }

    /// Encode f32 values in this dtype as little-endian bytes (round to nearest even).
    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            DType::F32 => bytemuck::cast_slice(values).to_vec(),
            DType::F16 => values.iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect(),
            DType::BF16 => values.iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect(),
            DType::U32 => values.iter().flat_map(|v| (*v as u32).to_le_bytes()).collect(),
        }
    }

    /// The value a stored element reads back as (for CPU references of low-precision weights).
    pub fn round(self, v: f32) -> f32 {
        match self {
            DType::F16 => half::f16::from_f32(v).to_f32(),
            DType::BF16 => half::bf16::from_f32(v).to_f32(),
            DType::F32 | DType::U32 => v,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Tensor {
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) name: Arc<str>,
    pub(crate) shape: Vec<usize>,
    pub(crate) dtype: DType,
    /// First element, counted from the start of the buffer.
    pub(crate) offset: usize,
    /// Elements between the starts of consecutive rows.
    pub(crate) row_stride: usize,
    /// A model parameter (uploaded with `upload_weight*` or `upload_parameter`): graphs count the
    /// bytes their dispatches read from such tensors.
    pub(crate) weight: bool,
    /// How the values of a weight fare in f16 (counted as they are uploaded), shared by its views.
    pub(crate) range: Option<Arc<RangeCounts>>,
}

/// Counts of a weight's values that f16 cannot hold: what the f16-operand GEMM paths would do to
/// them (docs/DESIGN.md, "Tuning per adapter").
#[derive(Debug, Default)]
pub(crate) struct RangeCounts {
    values: AtomicU64,
    beyond: AtomicU64,
    subnormal: AtomicU64,
}

/// A weight's values against f16's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct F16Range {
    /// Values counted (those written so far).
    pub values: u64,
    /// Values of magnitude 65520 or more: f16 rounds them to infinity.
    pub beyond: u64,
    /// Non-zero values below 2⁻¹⁴, f16's smallest normal: f16 keeps them with less precision (an
    /// absolute error of at most 2⁻²⁵) or, below 2⁻²⁵, flushes them to zero.
    pub subnormal: u64,
}

impl RangeCounts {
    /// Count `bytes` of `dtype` values (f16 values are counted, and never beyond).
    pub(crate) fn count_bytes(&self, dtype: DType, bytes: &[u8]) {
        let (mut beyond, mut subnormal) = (0u64, 0u64);
        let values = match dtype {
            DType::F32 => {
                for c in bytes.chunks_exact(4) {
                    let a = u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & 0x7fff_ffff;
                    beyond += (a >= 0x477f_f000) as u64; // 65520.0
                    subnormal += (a != 0 && a < 0x3880_0000) as u64; // 2^-14
                }
                bytes.len() / 4
            }
            DType::BF16 => {
                for c in bytes.chunks_exact(2) {
                    let a = u16::from_le_bytes([c[0], c[1]]) & 0x7fff;
                    beyond += (a >= 0x4780) as u64; // 65536, the first bf16 value f16 cannot hold
                    subnormal += (a != 0 && a < 0x3880) as u64;
                }
                bytes.len() / 2
            }
            DType::F16 | DType::U32 => bytes.len() / dtype.bytes(),
        };
        self.values.fetch_add(values as u64, Ordering::Relaxed);
        self.beyond.fetch_add(beyond, Ordering::Relaxed);
        self.subnormal.fetch_add(subnormal, Ordering::Relaxed);
    }

    pub(crate) fn snapshot(&self) -> F16Range {
        F16Range {
            values: self.values.load(Ordering::Relaxed),
            beyond: self.beyond.load(Ordering::Relaxed),
            subnormal: self.subnormal.load(Ordering::Relaxed),
        }
    }
}

impl Tensor {
    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn cols(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }
    pub fn rows(&self) -> usize {
        self.shape[..self.shape.len().saturating_sub(1)].iter().product()
    }
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn row_stride(&self) -> usize {
        self.row_stride
    }
    pub fn offset(&self) -> usize {
        self.offset
    }
    /// Whether this is a model parameter (see `Engine::upload_parameter`).
    pub fn is_weight(&self) -> bool {
        self.weight
    }
    /// For a weight: how its values fare in f16: all of its buffer's (a view or a part of a
    /// stacked arena is judged with the whole buffer), row padding included.
    pub fn f16_range(&self) -> Option<F16Range> {
        self.range.as_ref().map(|r| r.snapshot())
    }
    /// Whether every value of this weight survives rounding to f16 (no value beyond its range):
    /// the condition for the f16-operand GEMM paths. f16 weights always do; activations never
    /// count as weights.
    pub fn fits_f16(&self) -> bool {
        // Uncounted (no f16 path on the device, nothing written yet) is not "fits".
        self.dtype == DType::F16
            || self.range.as_ref().is_some_and(|r| r.snapshot().values > 0 && r.snapshot().beyond == 0)
    }
    pub fn is_contiguous(&self) -> bool {
        self.row_stride == self.cols()
    }
    /// Elements spanned from the first to one past the last, padding between rows included.
    pub fn extent(&self) -> usize {
        if self.is_empty() {
            0
        } else {
            (self.rows() - 1) * self.row_stride + self.cols()
        }
    }

    /// The same elements with a new shape. Needs contiguous rows unless the last dimension is kept.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.len() {
            return Err(Error::Shape(format!(
                "cannot reshape `{}` from {:?} to {:?}: {} vs {} elements",
                self.name,
                self.shape,
                shape,
                self.len(),
                n
            )));
        }
        let same_cols = shape.last() == self.shape.last();
        if !same_cols && !self.is_contiguous() {
            return Err(Error::Shape(format!(
                "cannot reshape strided view `{}` {:?} to {:?}",
                self.name, self.shape, shape
            )));
        }
        let mut t = self.clone();
        t.shape = shape.to_vec();
        if !same_cols {
            t.row_stride = t.cols();
        }
        Ok(t)
    }

    /// Rows `start..start + count` of the rows × cols view.
    pub fn slice_rows(&self, start: usize, count: usize) -> Result<Tensor> {
        if start + count > self.rows() {
            return Err(Error::Shape(format!(
                "rows {start}..{} out of range for `{}` with {} rows",
                start + count,
                self.name,
                self.rows()
            )));
        }
        let mut t = self.clone();
        t.offset += start * self.row_stride;
        t.shape = vec![count, self.cols()];
        Ok(t)
    }

    /// Columns `start..start + count` of every row (a strided view).
    pub fn slice_cols(&self, start: usize, count: usize) -> Result<Tensor> {
        if start + count > self.cols() {
            return Err(Error::Shape(format!(
                "columns {start}..{} out of range for `{}` with {} columns",
                start + count,
                self.name,
                self.cols()
            )));
        }
        let mut t = self.clone();
        t.offset += start;
        t.shape = vec![self.rows(), count];
        Ok(t)
    }

    pub(crate) fn expect_dtype(&self, d: DType, what: &str) -> Result<()> {
        if self.dtype != d {
            return Err(Error::Shape(format!(
                "{what}: `{}` is {}, expected {}",
                self.name,
                self.dtype.name(),
                d.name()
            )));
        }
        Ok(())
    }
}
