//! Tensors: a shape, a storage dtype and a region of a GPU buffer.
//!
//! A tensor is viewed as rows × cols (cols = last dimension, contiguous; rows = the product of the
//! others) with a row stride, so slices of fused tensors (q/k/v columns of one projection, rows of a
//! batch) are views, not copies. Weights in f16/bf16 are packed two per `u32` and unpacked in the
//! shaders, so no `shader-f16` feature is required. Quantized weights (int8, int4: `crate::quant`)
//! hold their integers in the tensor's buffer and their f32 scales in a second one.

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
    /// A weight matrix in signed 8-bit integers, one f32 scale per row (output channel).
    Int8,
    /// A weight matrix in 4-bit integers, one f32 scale per `group` consecutive values of a row
    /// (32, 64 or 128), two values per byte (`crate::quant`).
    Int4 {
        group: u32,
    },
}

/// The group sizes an int4 weight may have.
pub const INT4_GROUPS: [u32; 3] = [32, 64, 128];

impl DType {
    /// Bits per element.
    pub fn bits(self) -> usize {
        match self {
            DType::Int4 { .. } => 4,
            DType::Int8 => 8,
            DType::F16 | DType::BF16 => 16,
            DType::F32 | DType::U32 => 32,
        }
    }

    /// Bytes that `elements` values occupy (int4: two per byte, rounded up).
    pub fn bytes_for(self, elements: usize) -> usize {
        (elements * self.bits()).div_ceil(8)
    }

    /// Whether this is a quantized weight format (integers and scales).
    pub fn is_quantized(self) -> bool {
        matches!(self, DType::Int8 | DType::Int4 { .. })
    }

    /// Scales per row of a `cols`-wide matrix in this quantized format (1 for int8, cols / G for
    /// int4); an error naming `what` when the group does not divide the row or the dtype is not
    /// quantized.
    pub fn scales_per_row(self, cols: usize, what: &str) -> Result<usize> {
        match self {
            DType::Int8 => Ok(1),
            DType::Int4 { group } => {
                let g = group as usize;
                if !INT4_GROUPS.contains(&group) {
                    return Err(Error::Shape(format!("`{what}`: int4 group size {group} is not 32, 64 or 128")));
                }
                if cols == 0 || !cols.is_multiple_of(g) {
                    return Err(Error::Shape(format!(
                        "`{what}`: int4 groups of {g} do not divide its {cols} input features; choose a group that \
                         divides them or keep this matrix unquantized"
                    )));
                }
                Ok(cols / g)
            }
            d => Err(Error::Shape(format!("`{what}`: {} is not a quantized format", d.name()))),
        }
    }

    /// An int4 format, checking the group size.
    pub fn int4(group: u32) -> Result<DType> {
        if INT4_GROUPS.contains(&group) {
            Ok(DType::Int4 { group })
        } else {
            Err(Error::Shape(format!("int4 group size {group} is not 32, 64 or 128")))
        }
    }

    /// The `WDT` shader define for weight reads.
    pub fn wdt(self) -> Result<u32> {
        match self {
            DType::F32 => Ok(0),
            DType::F16 => Ok(1),
            DType::BF16 => Ok(2),
            DType::Int8 => Ok(3),
            DType::Int4 { .. } => Ok(4),
            DType::U32 => Err(Error::Shape("u32 tensors cannot be read as weights".into())),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            DType::U32 => "u32",
            DType::Int8 => "int8",
            DType::Int4 { group: 32 } => "int4-g32",
            DType::Int4 { group: 64 } => "int4-g64",
            DType::Int4 { group: 128 } => "int4-g128",
            DType::Int4 { .. } => "int4",
        }
    }

    /// A dtype by name: `f32`, `f16`, `bf16`, `int8`, `int4` (groups of 128) or `int4-gG`.
    pub fn parse(s: &str) -> Result<DType> {
        let lower = s.to_ascii_lowercase();
        match lower.as_str() {
            "f32" | "float32" => Ok(DType::F32),
            "f16" | "float16" => Ok(DType::F16),
            "bf16" | "bfloat16" => Ok(DType::BF16),
            "int8" => Ok(DType::Int8),
            "int4" => Ok(DType::Int4 { group: 128 }),
            _ => match lower.strip_prefix("int4-g").map(str::parse::<u32>) {
                Some(Ok(g)) => DType::int4(g),
                _ => Err(Error::Shape(format!(
                    "unknown dtype `{s}`; use f32, f16, bf16, int8, int4 or int4-g32/-g64/-g128"
                ))),
            },
        }
    }

    /// Encode f32 values in this dtype as little-endian bytes (round to nearest even). Quantized
    /// formats need their scales: `crate::quant::quantize`.
    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            DType::F32 => bytemuck::cast_slice(values).to_vec(),
            DType::F16 => values.iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect(),
            DType::BF16 => values.iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect(),
            DType::U32 => values.iter().flat_map(|v| (*v as u32).to_le_bytes()).collect(),
            DType::Int8 | DType::Int4 { .. } => Vec::new(),
        }
    }

    /// The value a stored element reads back as (for CPU references of low-precision weights;
    /// quantized values: `crate::quant::Quantized::dequantize`).
    pub fn round(self, v: f32) -> f32 {
        match self {
            DType::F16 => half::f16::from_f32(v).to_f32(),
            DType::BF16 => half::bf16::from_f32(v).to_f32(),
            DType::F32 | DType::U32 | DType::Int8 | DType::Int4 { .. } => v,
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
    /// A quantized weight's f32 scales, row-major: `DType::scales_per_row` per row of the buffer.
    pub(crate) scales: Option<wgpu::Buffer>,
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
            DType::F16 | DType::U32 => bytes.len() / dtype.bytes_for(1),
            // Integers: their scales are counted (`count_scales`).
            DType::Int8 | DType::Int4 { .. } => 0,
        };
        self.values.fetch_add(values as u64, Ordering::Relaxed);
        self.beyond.fetch_add(beyond, Ordering::Relaxed);
        self.subnormal.fetch_add(subnormal, Ordering::Relaxed);
    }

    /// Count a quantized weight's scales: the f16-operand paths stage int8 values as the integers
    /// (their scale joins in the epilogue), int4 values as `(q − 8)·scale`, up to 8·scale.
    pub(crate) fn count_scales(&self, dtype: DType, scales: &[f32]) {
        let beyond = match dtype {
            DType::Int4 { .. } => scales.iter().filter(|s| s.abs() * 8.0 >= 65520.0).count(),
            _ => 0,
        };
        self.values.fetch_add(scales.len() as u64, Ordering::Relaxed);
        self.beyond.fetch_add(beyond as u64, Ordering::Relaxed);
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

    /// Columns `start..start + count` of every row (a strided view). Not of a quantized weight,
    /// whose scales are laid out by whole rows.
    pub fn slice_cols(&self, start: usize, count: usize) -> Result<Tensor> {
        if self.dtype.is_quantized() {
            return Err(Error::Shape(format!(
                "`{}` is {}: its columns cannot be sliced",
                self.name,
                self.dtype.name()
            )));
        }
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

    /// A quantized weight's scales as an f32 tensor: the rows of this view, `scales_per_row`
    /// each, so that binding it windows the scales as the view windows the integers.
    pub(crate) fn scale_tensor(&self) -> Result<Option<Tensor>> {
        let Some(buffer) = &self.scales else { return Ok(None) };
        let spr = self.dtype.scales_per_row(self.row_stride, &self.name)?;
        if !self.offset.is_multiple_of(self.row_stride) {
            return Err(Error::Shape(format!("`{}`: a view of a quantized weight starts inside a row", self.name)));
        }
        Ok(Some(Tensor {
            buffer: buffer.clone(),
            name: format!("{} scales", self.name).into(),
            shape: vec![self.rows(), spr],
            dtype: DType::F32,
            offset: self.offset / self.row_stride * spr,
            row_stride: spr,
            weight: true,
            range: None,
            scales: None,
        }))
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
