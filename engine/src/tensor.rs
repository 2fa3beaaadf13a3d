//! Tensors: a shape, a storage dtype and a region of a GPU buffer.
//!
//! A tensor is viewed as rows × cols (cols = last dimension, contiguous; rows = the product of the
//! others) with a row stride, so slices of fused tensors (q/k/v columns of one projection, rows of a
//! batch) are views, not copies. Weights in f16/bf16 are packed two per `u32` and unpacked in the
//! shaders, so no `shader-f16` feature is required.

use crate::error::{Error, Result};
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
