//! Where a model's weights come from. A model's constructor names each tensor once, through a
//! [`Weights`] source, and the same constructor serves two purposes:
//! * [`Load`] reads the tensors from a checkpoint and uploads them (mode [`Live`]: the model
//!   holds GPU tensors and can record graphs);
//! * [`Manifest`] only writes down each key, shape and placement (mode [`Spec`]: the model holds
//!   nothing), which is what synthesis, conversion and `inspect` need.
//!
//! So the list of weight names is the loading code itself (candle's `VarBuilder` plays the same
//! trick by building models against zeros).

use super::quantization::Quantization;
use crate::error::{ModelError, Result};
use std::cell::RefCell;
use std::fmt::Display;
use std::rc::Rc;
use std::sync::Arc;
use worldtokens_engine::{DType, Engine, Quantized, Tensor, WeightRows};
use worldtokens_loader::package::{QUANT_KEY, SCALE_SUFFIX};
use worldtokens_loader::{Checkpoint, FileDtype, TensorData};

/// What a model holds for each weight: GPU tensors when loaded, nothing when only declared.
pub trait Mode {
    /// A tensor on the GPU.
    type Gpu;
    /// A tensor that stays in the (memory-mapped) checkpoint on the host.
    type Host;
    /// Rows `start..start + count` of a matrix.
    fn rows(t: &Self::Gpu, start: usize, count: usize) -> Result<Self::Gpu>;
    /// Elements `start..start + count` of a vector.
    fn elements(t: &Self::Gpu, start: usize, count: usize) -> Result<Self::Gpu>;
}

/// Weights loaded: models in this mode record graphs.
pub struct Live;
/// Weights declared only: models in this mode list their tensors.
pub struct Spec;

impl Mode for Live {
    type Gpu = Tensor;
    type Host = HostTensor;
    fn rows(t: &Tensor, start: usize, count: usize) -> Result<Tensor> {
        Ok(t.slice_rows(start, count)?)
    }
    fn elements(t: &Tensor, start: usize, count: usize) -> Result<Tensor> {
        Ok(t.reshape(&[1, t.len()])?.slice_cols(start, count)?.reshape(&[count])?)
    }
}

/// What a declared tensor stands for: nothing, except that a fused buffer remembers its label,
/// so the parts written into it are declared as its parts.
#[derive(Clone, Debug, Default)]
pub struct Declared {
    /// A matrix buffer's full key and shape.
    arena: Option<Rc<(String, Vec<usize>)>>,
}

impl Mode for Spec {
    type Gpu = Declared;
    type Host = ();
    fn rows(t: &Declared, _: usize, _: usize) -> Result<Declared> {
        Ok(t.clone())
    }
    fn elements(t: &Declared, _: usize, _: usize) -> Result<Declared> {
        Ok(t.clone())
    }
}

/// How the engine holds a tensor of a policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Placement {
    /// A weight matrix on the GPU, in the runtime dtype, rows padded to 8 columns.
    Matrix,
    /// A vector (norm weight, bias) or a learned query / token table, on the GPU in f32.
    F32,
    /// A table read on the host (the token embeddings are gathered row by row, the vision
    /// position table is resampled per image grid).
    Host,
}

/// One declared tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WeightSpec {
    pub key: String,
    pub shape: Vec<usize>,
    pub placement: Placement,
    /// The fused buffer a matrix is written into (its label's full key and the buffer's shape),
    /// which decides its format in a quantized policy (`super::quantization`).
    pub arena: Option<(String, Vec<usize>)>,
}

impl WeightSpec {
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// The key and shape that decide this matrix's format under a quantization plan: its fused
    /// buffer's when it has one, else its own.
    pub fn format_key(&self) -> (&str, &[usize]) {
        match &self.arena {
            Some((label, shape)) => (label, shape),
            None => (&self.key, &self.shape),
        }
    }
}

/// A source of named weights under a key prefix.
pub trait Weights: Sized {
    type Mode: Mode;

    /// The same source under `prefix.sub`.
    fn pp(&self, sub: impl Display) -> Self;
    /// The full key of `name` under this prefix.
    fn key(&self, name: &str) -> String;
    /// A linear layer's weight `(out, in…)`, flattened to `(out, Π in)`, in the runtime dtype.
    fn matrix(&self, name: &str, shape: &[usize]) -> Result<<Self::Mode as Mode>::Gpu>;
    /// One buffer that layers of several blocks fill (`matrix_in`, `f32_in`), so that one GEMM, or
    /// one batched GEMM, computes them all: `rows` rows of `inputs`-wide matrices in the runtime
    /// dtype, or with `inputs = None` a vector of `rows` f32 values. `label` names it on the GPU.
    fn arena(&self, label: &str, rows: usize, inputs: Option<usize>) -> Result<<Self::Mode as Mode>::Gpu>;
    /// The matrix `name` `(out, inputs)` written into rows `row..row + out` of `arena`; the
    /// layer holds that view.
    fn matrix_in(
        &self,
        arena: &<Self::Mode as Mode>::Gpu,
        row: usize,
        name: &str,
        shape: [usize; 2],
    ) -> Result<<Self::Mode as Mode>::Gpu>;
    /// The f32 vector `name` of `len` written into `arena` (a vector arena) from element `at` on.
    fn f32_in(
        &self,
        arena: &<Self::Mode as Mode>::Gpu,
        at: usize,
        name: &str,
        len: usize,
    ) -> Result<<Self::Mode as Mode>::Gpu>;
    /// A vector or table in f32, viewed as rows × last dimension.
    fn f32(&self, name: &str, shape: &[usize]) -> Result<<Self::Mode as Mode>::Gpu>;
    /// A tensor left in the checkpoint, read on the host.
    fn host(&self, name: &str, shape: &[usize]) -> Result<<Self::Mode as Mode>::Host>;
    /// The shape the checkpoint gives `name`, where there is a checkpoint to ask (models use it
    /// to tell variants apart that the config cannot); `None` when declaring.
    fn shape_of(&self, name: &str) -> Option<Vec<usize>>;
}

fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Loads weights from a checkpoint onto the engine: matrices in `dtype`, the rest in f32.
///
/// Quantized matrices: a converted file's (its metadata names the plan; each quantized matrix is
/// its integers and `<key>_scale`) upload as they are stored. With a quantized `dtype` and a
/// file that is not quantized, matrices are quantized on the host as they load (round to nearest,
/// what `convert --quantize` writes), those the rule keeps in bf16.
#[derive(Clone)]
pub struct Load<'a> {
    engine: &'a Engine,
    ckpt: &'a Arc<Checkpoint>,
    /// The dtype of the matrices that are not quantized.
    dtype: DType,
    /// The quantization plan, or why the file's could not be read (reported at the first load).
    quant: std::result::Result<Option<Arc<Quantization>>, String>,
    prefix: String,
}

impl<'a> Load<'a> {
    pub fn new(engine: &'a Engine, ckpt: &'a Arc<Checkpoint>, dtype: DType) -> Load<'a> {
        let quant = match (Quantization::of_checkpoint(ckpt), dtype.is_quantized()) {
            (Err(e), _) => Err(e.to_string()),
            (Ok(Some(file)), true) if file.format != dtype => Err(format!(
                "the file is quantized as {}; it cannot load as {} (convert the 16-bit policy instead)",
                file.format.name(),
                dtype.name()
            )),
            (Ok(Some(file)), _) => Ok(Some(Arc::new(file))),
            (Ok(None), true) => Ok(Some(Arc::new(Quantization { format: dtype, keep: Vec::new() }))),
            (Ok(None), false) => Ok(None),
        };
        let dtype = if dtype.is_quantized() { DType::BF16 } else { dtype };
        Load { engine, ckpt, dtype, quant, prefix: String::new() }
    }

    /// Whether the plan is the file's (its quantized matrices must be stored as integers), not a
    /// quantization applied while loading.
    fn file_plan(&self) -> bool {
        self.ckpt.metadata(QUANT_KEY).is_some()
    }

    /// The integers of a matrix the plan quantizes, or floats to quantize here: a quantized
    /// file must hold its integers (floats where its plan has integers: refused, naming them).
    fn quantized_source(&self, key: &str, shape: [usize; 2], format: DType) -> Result<Option<(&[u8], Vec<f32>)>> {
        let stored = self.stored_quantized(key, shape, format)?;
        if stored.is_none() && self.file_plan() {
            if let Some(t) = self.ckpt.get(key) {
                return Err(ModelError::Input(format!(
                    "tensor `{key}` is stored as {:?}, but the file's quantization plan gives it {} (and `{key}{SCALE_SUFFIX}`): \
                     the file is inconsistent; reconvert the policy",
                    t.dtype,
                    format.name()
                )));
            }
        }
        Ok(stored)
    }

    /// The format of the matrix (or fused buffer) `key` of `shape`: quantized or `self.dtype`.
    fn format_of(&self, key: &str, shape: &[usize]) -> Result<DType> {
        match &self.quant {
            Err(e) => Err(ModelError::Input(e.clone())),
            Ok(q) => Ok(q.as_ref().and_then(|q| q.format_of(key, shape)).unwrap_or(self.dtype)),
        }
    }

    /// The quantized matrix `key` of `shape` (out, in) as a file stores it: its integers (borrowed
    /// from the mapping) and scales, checked against the shape and `format`; `None` when the file
    /// holds it as floats.
    fn stored_quantized(&self, key: &str, shape: [usize; 2], format: DType) -> Result<Option<(&[u8], Vec<f32>)>> {
        let Some(t) = self.ckpt.get(key) else { return Ok(None) };
        if !matches!(t.dtype, FileDtype::I8 | FileDtype::U8) {
            return Ok(None);
        }
        let (rows, cols) = (shape[0], shape[1]);
        let bad = |why: String| ModelError::Input(format!("quantized tensor `{key}`: {why}"));
        let scale_key = format!("{key}{SCALE_SUFFIX}");
        let s = self.ckpt.get(&scale_key).ok_or_else(|| bad(format!("its scales `{scale_key}` are missing")))?;
        if s.dtype != FileDtype::F32 {
            return Err(bad(format!("its scales `{scale_key}` are {:?}, expected F32", s.dtype)));
        }
        // The format the file's shapes say, which must be the one the plan gives this matrix.
        let stored = match (t.dtype, s.shape) {
            (FileDtype::I8, _) => DType::Int8,
            (_, [_, groups]) if *groups > 0 && cols.is_multiple_of(*groups) => {
                DType::int4((cols / groups) as u32).map_err(|e| bad(e.to_string()))?
            }
            (_, other) => return Err(bad(format!("int4 scales of shape {other:?} do not group its {cols} inputs"))),
        };
        if stored != format {
            return Err(bad(format!("stored as {}, but the file's plan gives it {}", stored.name(), format.name())));
        }
        let want_data = [rows, if stored == DType::Int8 { cols } else { cols / 2 }];
        let want_scales: Vec<usize> = if stored == DType::Int8 { vec![rows] } else { vec![rows, s.shape[1]] };
        if t.shape != want_data || s.shape != want_scales.as_slice() {
            return Err(bad(format!(
                "integers {:?} and scales {:?}; the configs call for {want_data:?} and {want_scales:?} ({} of {shape:?})",
                t.shape,
                s.shape,
                stored.name()
            )));
        }
        let scales: Vec<f32> = s.bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Quantized::check(stored, rows, cols, t.bytes, &scales, key)?;
        Ok(Some((t.bytes, scales)))
    }
}

impl Weights for Load<'_> {
    type Mode = Live;

    fn pp(&self, sub: impl Display) -> Self {
        Load { prefix: join(&self.prefix, &sub.to_string()), ..self.clone() }
    }

    fn key(&self, name: &str) -> String {
        join(&self.prefix, name)
    }

    fn matrix(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let key = self.key(name);
        let (rows, cols) = (shape[0], shape[1..].iter().product::<usize>());
        let format = self.format_of(&key, shape)?;
        // Before any host conversion: a matrix too large for one buffer fails here, naming the limit.
        self.engine.check_fits(&key, &[rows, cols], format, Some(cols.div_ceil(8) * 8))?;
        if format.is_quantized() {
            if let Some((data, scales)) = self.quantized_source(&key, [rows, cols], format)? {
                return Ok(self.engine.upload_quantized(&key, &[rows, cols], format, data, &scales)?);
            }
        }
        let t = self.require_float(&key, shape)?;
        if file_dtype(t.dtype) == Some(format) {
            // Already in the storage dtype (a converted file, or a bf16 checkpoint run in bf16).
            return Ok(self.engine.upload_weight_bytes(&key, &[rows, cols], format, t.bytes)?);
        }
        // Converted (or quantized) on the host.
        Ok(self.engine.upload_weight(&key, &[rows, cols], format, &t.to_f32()?)?)
    }

    fn arena(&self, label: &str, rows: usize, inputs: Option<usize>) -> Result<Tensor> {
        let label = self.key(label);
        Ok(match inputs {
            Some(cols) => {
                let format = self.format_of(&label, &[rows, cols])?;
                self.engine.check_fits(&label, &[rows, cols], format, Some(cols.div_ceil(8) * 8))?;
                self.engine.weight_arena(&label, &[rows, cols], format)?
            }
            None => self.engine.upload_parameter(&label, &[rows], &vec![0.0; rows])?,
        })
    }

    fn matrix_in(&self, arena: &Tensor, row: usize, name: &str, shape: [usize; 2]) -> Result<Tensor> {
        let key = self.key(name);
        if shape[1] != arena.cols() || row + shape[0] > arena.rows() {
            return Err(ModelError::Input(format!(
                "`{key}` {shape:?} does not fit rows {row}.. of `{}` {:?}",
                arena.name(),
                arena.shape()
            )));
        }
        // The part takes its buffer's format (decided by the buffer's label).
        let format = arena.dtype();
        let stored = if format.is_quantized() { self.quantized_source(&key, shape, format)? } else { None };
        if let Some((data, scales)) = stored {
            self.engine.write_weight_rows(arena, row, WeightRows::Quantized { data, scales: &scales })?;
        } else {
            let t = self.require_float(&key, &shape)?;
            if file_dtype(t.dtype) == Some(format) {
                self.engine.write_weight_rows(arena, row, WeightRows::Bytes(t.bytes))?;
            } else {
                self.engine.write_weight_rows(arena, row, WeightRows::F32(&t.to_f32()?))?;
            }
        }
        Ok(arena.slice_rows(row, shape[0])?)
    }

    fn f32_in(&self, arena: &Tensor, at: usize, name: &str, len: usize) -> Result<Tensor> {
        let key = self.key(name);
        let t = self.ckpt.require(&key, &[len])?;
        let view = Live::elements(arena, at, len)?;
        self.engine.write(&view, &t.to_f32()?)?;
        Ok(view)
    }

    fn f32(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let key = self.key(name);
        let t = self.ckpt.require(&key, shape)?;
        self.engine.check_fits(&key, shape, DType::F32, None)?;
        Ok(self.engine.upload_parameter(&key, shape, &t.to_f32()?)?)
    }

    fn host(&self, name: &str, shape: &[usize]) -> Result<HostTensor> {
        let key = self.key(name);
        self.ckpt.require(&key, shape)?;
        Ok(HostTensor { ckpt: self.ckpt.clone(), key })
    }

    fn shape_of(&self, name: &str) -> Option<Vec<usize>> {
        let t = self.ckpt.get(&self.key(name))?;
        match (t.dtype, t.shape) {
            // Packed int4: two values a byte, so the matrix is twice as wide as the tensor.
            (FileDtype::U8, [rows, half]) => Some(vec![*rows, 2 * half]),
            _ => Some(t.shape.to_vec()),
        }
    }
}

impl Load<'_> {
    /// The floating-point matrix `key` of `shape`; an integer tensor here is a quantized matrix
    /// where the plan has none (a file whose parts disagree with its metadata).
    fn require_float(&self, key: &str, shape: &[usize]) -> Result<TensorData<'_>> {
        if let Some(t) = self.ckpt.get(key).filter(|t| matches!(t.dtype, FileDtype::I8 | FileDtype::U8)) {
            return Err(ModelError::Input(format!(
                "tensor `{key}` holds {:?} integers, but the file's quantization plan keeps this matrix in {} \
                 (a fused layer's parts must share a format; reconvert the policy)",
                t.dtype,
                self.dtype.name()
            )));
        }
        Ok(self.ckpt.require(key, shape)?)
    }
}

/// The runtime dtype a file dtype is already in, if any.
fn file_dtype(d: FileDtype) -> Option<DType> {
    match d {
        FileDtype::F32 => Some(DType::F32),
        FileDtype::F16 => Some(DType::F16),
        FileDtype::BF16 => Some(DType::BF16),
        _ => None,
    }
}

/// A tensor left in its memory-mapped checkpoint (checked present with its shape at load).
#[derive(Clone)]
pub struct HostTensor {
    ckpt: Arc<Checkpoint>,
    key: String,
}

impl HostTensor {
    pub fn data(&self) -> Result<TensorData<'_>> {
        self.ckpt.get(&self.key).ok_or_else(|| ModelError::Input(format!("tensor `{}` left the checkpoint", self.key)))
    }
}

/// Declares weights without loading anything: each call appends a [`WeightSpec`].
#[derive(Clone, Default)]
pub struct Manifest {
    list: Rc<RefCell<Vec<WeightSpec>>>,
    prefix: String,
}

impl Manifest {
    /// Run `declare` (a model constructor) against a fresh manifest and return what it declared,
    /// in declaration order.
    pub fn collect<T>(declare: impl FnOnce(&Manifest) -> Result<T>) -> Result<Vec<WeightSpec>> {
        let m = Manifest::default();
        declare(&m)?;
        let list = m.list.borrow().clone();
        Ok(list)
    }

    fn push(&self, name: &str, shape: &[usize], placement: Placement, arena: Option<(String, Vec<usize>)>) {
        self.list.borrow_mut().push(WeightSpec { key: self.key(name), shape: shape.to_vec(), placement, arena });
    }
}

impl Weights for Manifest {
    type Mode = Spec;

    fn pp(&self, sub: impl Display) -> Self {
        Manifest { list: self.list.clone(), prefix: join(&self.prefix, &sub.to_string()) }
    }

    fn key(&self, name: &str) -> String {
        join(&self.prefix, name)
    }

    fn matrix(&self, name: &str, shape: &[usize]) -> Result<Declared> {
        self.push(name, shape, Placement::Matrix, None);
        Ok(Declared::default())
    }

    fn arena(&self, label: &str, rows: usize, inputs: Option<usize>) -> Result<Declared> {
        // A matrix buffer remembers its label and shape: its parts are declared with them.
        Ok(Declared { arena: inputs.map(|cols| Rc::new((self.key(label), vec![rows, cols]))) })
    }

    fn matrix_in(&self, arena: &Declared, _row: usize, name: &str, shape: [usize; 2]) -> Result<Declared> {
        self.push(name, &shape, Placement::Matrix, arena.arena.as_deref().cloned());
        Ok(arena.clone())
    }

    fn f32_in(&self, _arena: &Declared, _at: usize, name: &str, len: usize) -> Result<Declared> {
        self.push(name, &[len], Placement::F32, None);
        Ok(Declared::default())
    }

    fn f32(&self, name: &str, shape: &[usize]) -> Result<Declared> {
        self.push(name, shape, Placement::F32, None);
        Ok(Declared::default())
    }

    fn host(&self, name: &str, shape: &[usize]) -> Result<()> {
        self.push(name, shape, Placement::Host, None);
        Ok(())
    }

    fn shape_of(&self, _name: &str) -> Option<Vec<usize>> {
        None
    }
}
