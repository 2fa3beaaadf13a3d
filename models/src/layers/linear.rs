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
        let (weight, bias) = w.stacked(names, outs, inp, bias)?;
        Ok(Linear { weight, bias })
    }

    /// `in → out` without a bias.
    pub fn plain(w: &impl Weights<Mode = M>, out: usize, inp: usize) -> Result<Linear<M>> {
        Linear::new(w, out, &[inp], false)
    }
}

impl Linear {
    /// `y = epilogue(x·Wᵀ + b)`; with `Epilogue::RESIDUAL`, `y += x·Wᵀ + b`.
    pub fn record(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor, ep: Epilogue) -> Result<()> {
        Ok(kernels::linear(rec, x, &self.weight, self.bias.as_ref(), y, ep)?)
    }

    /// [`Self::record`] of an [`Input`], its norm fused into the GEMM.
    pub fn record_input(&self, rec: &mut Recorder, input: Input, y: &Tensor, ep: Epilogue) -> Result<()> {
        match &input.norm {
            None => self.record(rec, input.x, y, ep),
            Some(n) => {
                Ok(kernels::linear_normed(rec, n, input.flag, input.x, &self.weight, self.bias.as_ref(), y, ep)?)
            }
        }
    }
}
