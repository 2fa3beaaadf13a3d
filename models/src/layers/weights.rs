//! Where a model's weights come from. A model's constructor names each tensor once, through a
//! [`Weights`] source, and the same constructor serves two purposes:
//! * [`Load`] reads the tensors from a checkpoint and uploads them (mode [`Live`]: the model
//!   holds GPU tensors and can record graphs);
//! * [`Manifest`] only writes down each key, shape and placement (mode [`Spec`]: the model holds
//!   nothing), which is what synthesis, conversion and `inspect` need.
//!
//! So the list of weight names is the loading code itself (candle's `VarBuilder` plays the same
//! trick by building models against zeros).

use crate::error::{ModelError, Result};
use std::cell::RefCell;
use std::fmt::Display;
use std::rc::Rc;
use std::sync::Arc;
use worldtokens_engine::{DType, Engine, Tensor, WeightRows};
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

impl Mode for Spec {
    type Gpu = ();
    type Host = ();
    fn rows(_: &(), _: usize, _: usize) -> Result<()> {
        Ok(())
    }
    fn elements(_: &(), _: usize, _: usize) -> Result<()> {
        Ok(())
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
}

impl WeightSpec {
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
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
#[derive(Clone)]
pub struct Load<'a> {
    engine: &'a Engine,
    ckpt: &'a Arc<Checkpoint>,
    dtype: DType,
    prefix: String,
}

impl<'a> Load<'a> {
    pub fn new(engine: &'a Engine, ckpt: &'a Arc<Checkpoint>, dtype: DType) -> Load<'a> {
        Load { engine, ckpt, dtype, prefix: String::new() }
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
        let t = self.ckpt.require(&key, shape)?;
        let (rows, cols) = (shape[0], shape[1..].iter().product::<usize>());
        // Before any host conversion: a matrix too large for one buffer fails here, naming the limit.
        self.engine.check_fits(&key, &[rows, cols], self.dtype, Some(cols.div_ceil(8) * 8))?;
        if file_dtype(t.dtype) == Some(self.dtype) {
            // Already in the storage dtype (a converted file, or a bf16 checkpoint run in bf16).
            return Ok(self.engine.upload_weight_bytes(&key, &[rows, cols], self.dtype, t.bytes)?);
        }
        Ok(self.engine.upload_weight(&key, &[rows, cols], self.dtype, &t.to_f32()?)?)
    }

    fn arena(&self, label: &str, rows: usize, inputs: Option<usize>) -> Result<Tensor> {
        let label = self.key(label);
        Ok(match inputs {
            Some(cols) => {
                self.engine.check_fits(&label, &[rows, cols], self.dtype, Some(cols.div_ceil(8) * 8))?;
                self.engine.weight_arena(&label, &[rows, cols], self.dtype)?
            }
            None => self.engine.upload_parameter(&label, &[rows], &vec![0.0; rows])?,
        })
    }

    fn matrix_in(&self, arena: &Tensor, row: usize, name: &str, shape: [usize; 2]) -> Result<Tensor> {
        let key = self.key(name);
        let t = self.ckpt.require(&key, &shape)?;
        if shape[1] != arena.cols() || row + shape[0] > arena.rows() {
            return Err(ModelError::Input(format!(
                "`{key}` {shape:?} does not fit rows {row}.. of `{}` {:?}",
                arena.name(),
                arena.shape()
            )));
        }
        if file_dtype(t.dtype) == Some(self.dtype) {
            self.engine.write_weight_rows(arena, row, WeightRows::Bytes(t.bytes))?;
        } else {
            self.engine.write_weight_rows(arena, row, WeightRows::F32(&t.to_f32()?))?;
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
        self.ckpt.get(&self.key(name)).map(|t| t.shape.to_vec())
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

    fn push(&self, name: &str, shape: &[usize], placement: Placement) {
        self.list.borrow_mut().push(WeightSpec { key: self.key(name), shape: shape.to_vec(), placement });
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

    fn matrix(&self, name: &str, shape: &[usize]) -> Result<()> {
        self.push(name, shape, Placement::Matrix);
        Ok(())
    }

    fn arena(&self, _label: &str, _rows: usize, _inputs: Option<usize>) -> Result<()> {
        Ok(())
    }

    fn matrix_in(&self, _arena: &(), _row: usize, name: &str, shape: [usize; 2]) -> Result<()> {
        self.push(name, &shape, Placement::Matrix);
        Ok(())
    }

    fn f32_in(&self, _arena: &(), _at: usize, name: &str, len: usize) -> Result<()> {
        self.push(name, &[len], Placement::F32);
        Ok(())
    }

    fn f32(&self, name: &str, shape: &[usize]) -> Result<()> {
        self.push(name, shape, Placement::F32);
        Ok(())
    }

    fn host(&self, name: &str, shape: &[usize]) -> Result<()> {
        self.push(name, shape, Placement::Host);
        Ok(())
    }

    fn shape_of(&self, _name: &str) -> Option<Vec<usize>> {
        None
    }
}
