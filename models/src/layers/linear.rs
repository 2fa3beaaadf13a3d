//! A linear layer `y = x·Wᵀ + b`, with the GEMM's epilogue (activation, residual accumulate).

use super::weights::{Live, Mode, Weights};
use crate::error::Result;
use worldtokens_engine::kernels::{self, Epilogue, FiniteFlag, Norm};
use worldtokens_engine::{Recorder, Tensor};

/// A layer's input: rows of `x`, normalized by `norm` as the GEMM reads them when there is one
/// (the norm before a layer fused into it: no dispatch, no normed copy), raising `flag` when a row
/// is not finite.
#[derive(Clone, Copy)]
pub struct Input<'a> {
    pub x: &'a Tensor,
    pub norm: Option<Norm<'a>>,
    pub flag: Option<FiniteFlag<'a>>,
}

impl<'a> Input<'a> {
    /// `x` as it is.
    pub fn plain(x: &'a Tensor) -> Input<'a> {
        Input { x, norm: None, flag: None }
    }

    /// `norm(x)`, raising `flag` on a non-finite row.
    pub fn normed(x: &'a Tensor, norm: Norm<'a>, flag: Option<FiniteFlag<'a>>) -> Input<'a> {
        Input { x, norm: Some(norm), flag }
    }
}

/// The shared buffers of layers stacked across blocks ([`Linear::stacked_in`]): a matrix arena and,
/// for biased layers, a vector arena with one value per matrix row.
pub struct Stack<M: Mode = Live> {
    pub weight: M::Gpu,
    pub bias: Option<M::Gpu>,
}

impl<M: Mode> Stack<M> {
    /// Room for `rows` rows of `inputs`-wide layers (with their biases when `bias`).
    pub fn new(w: &impl Weights<Mode = M>, label: &str, rows: usize, inputs: usize, bias: bool) -> Result<Stack<M>> {
        Ok(Stack {
            weight: w.arena(&format!("{label}.weight"), rows, Some(inputs))?,
            bias: if bias { Some(w.arena(&format!("{label}.bias"), rows, None)?) } else { None },
        })
    }

    /// The stack as one layer: every stacked layer's output side by side.
    pub fn linear(&self) -> Linear<M>
    where
        M::Gpu: Clone,
    {
        Linear { weight: self.weight.clone(), bias: self.bias.clone() }
    }
}

/// `weight` (out, in) and an optional `bias` (out), as checkpoints name them.
pub struct Linear<M: Mode = Live> {
    pub weight: M::Gpu,
    pub bias: Option<M::Gpu>,
}

impl<M: Mode> Linear<M> {
    /// A layer from `inputs` features (any leading shape, flattened, as a convolution's
    /// `(in, t, p, p)`) to `out`.
    pub fn new(w: &impl Weights<Mode = M>, out: usize, inputs: &[usize], bias: bool) -> Result<Linear<M>> {
        let shape: Vec<usize> = std::iter::once(out).chain(inputs.iter().copied()).collect();
        Ok(Linear { weight: w.matrix("weight", &shape)?, bias: if bias { Some(w.f32("bias", &[out])?) } else { None } })
    }

    /// The usual 2-D layer `in → out` with a bias.
    pub fn biased(w: &impl Weights<Mode = M>, out: usize, inp: usize) -> Result<Linear<M>> {
        Linear::new(w, out, &[inp], true)
    }

    /// Layers under the scopes `names`, each `inp → outs[i]` (with its bias when `bias`), stacked
    /// into one: y's columns are their outputs side by side, computed by one GEMM.
    pub fn stacked(
        w: &impl Weights<Mode = M>,
        names: &[&str],
        outs: &[usize],
        inp: usize,
        bias: bool,
    ) -> Result<Linear<M>> {
        // A stack of its own: the same arena and per-part writes as the cross-block stacks.
        let stack = Stack::new(w, &format!("{{{}}}", names.join(",")), outs.iter().sum(), inp, bias)?;
        Linear::stacked_in(w, names, outs, inp, &stack, 0)
    }

    /// [`Self::stacked`] into rows `row..` of a shared [`Stack`] (several blocks' layers in one
    /// buffer): the layer holds views of its rows.
    pub fn stacked_in(
        w: &impl Weights<Mode = M>,
        names: &[&str],
        outs: &[usize],
        inp: usize,
        stack: &Stack<M>,
        row: usize,
    ) -> Result<Linear<M>> {
        // Declared part by part, weight then bias, as the unstacked layers are.
        let mut at = row;
        for (n, &o) in names.iter().zip(outs) {
            w.matrix_in(&stack.weight, at, &format!("{n}.weight"), [o, inp])?;
            if let Some(b) = &stack.bias {
                w.f32_in(b, at, &format!("{n}.bias"), o)?;
            }
            at += o;
        }
        let rows = at - row;
        let bias = match &stack.bias {
            Some(b) => Some(M::elements(b, row, rows)?),
            None => None,
        };
        Ok(Linear { weight: M::rows(&stack.weight, row, rows)?, bias })
    }

    /// `in → out` without a bias.
    pub fn plain(w: &impl Weights<Mode = M>, out: usize, inp: usize) -> Result<Linear<M>> {
        Linear::new(w, out, &[inp], false)
    }
}

impl Linear {
    /// `y = epilogue(x·Wᵀ + b)`; with `Epilogue::RESIDUAL`, `y += x·Wᵀ + b`.
    pub fn record(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor, ep: Epilogue) -> Result<()> {
        Ok(self.gemm(x, y, ep).record(rec)?)
    }

    /// [`Self::record`] that also adds `euler.dt · y` into `euler.target` (one flow step's Euler
    /// update in the GEMM that computes its velocity).
    pub fn record_euler(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor, euler: kernels::Euler) -> Result<()> {
        Ok(kernels::Linear { euler: Some(euler), ..self.gemm(x, y, Epilogue::NONE) }.record(rec)?)
    }

    /// [`Self::record`] of an [`Input`], its norm fused into the GEMM.
    pub fn record_input(&self, rec: &mut Recorder, input: Input, y: &Tensor, ep: Epilogue) -> Result<()> {
        let norm = input.norm.as_ref().map(|n| (n, input.flag));
        Ok(kernels::Linear { norm, ..self.gemm(input.x, y, ep) }.record(rec)?)
    }

    /// The engine's description of this layer's GEMM of `x` into `y`.
    fn gemm<'a>(&'a self, x: &'a Tensor, y: &'a Tensor, ep: Epilogue) -> kernels::Linear<'a> {
        kernels::Linear { bias: self.bias.as_ref(), epilogue: ep, ..kernels::Linear::new(x, &self.weight, y) }
    }
}
