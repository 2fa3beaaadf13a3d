//! Normalizations: LayerNorm (with or without its affine weights), RMSNorm, and the DiT's
//! AdaLN-modulated LayerNorm whose scale and shift come from the timestep embedding.

use super::linear::Linear;
use super::weights::{Live, Mode, Weights};
use crate::error::Result;
use worldtokens_engine::kernels::{self, Epilogue, FiniteFlag, Modulation, Norm, NormKind};
use worldtokens_engine::{Recorder, Tensor};

/// LayerNorm over the last dimension; `weight` and `bias` are absent for an affine-free norm.
pub struct LayerNorm<M: Mode = Live> {
    pub weight: Option<M::Gpu>,
    pub bias: Option<M::Gpu>,
    pub eps: f32,
}

impl<M: Mode> LayerNorm<M> {
    /// A norm with its `weight` and `bias` of `len`.
    pub fn new(w: &impl Weights<Mode = M>, len: usize, eps: f32) -> Result<LayerNorm<M>> {
        Ok(LayerNorm { weight: Some(w.f32("weight", &[len])?), bias: Some(w.f32("bias", &[len])?), eps })
    }

    /// A norm without weights (`elementwise_affine=False`).
    pub fn no_affine(eps: f32) -> LayerNorm<M> {
        LayerNorm { weight: None, bias: None, eps }
    }
}

impl LayerNorm {
    /// The norm as a kernel description (to fuse it into the next layer's GEMM).
    pub fn spec(&self) -> Norm<'_> {
        Norm {
            kind: NormKind::Layer,
            eps: self.eps,
            weight: self.weight.as_ref(),
            bias: self.bias.as_ref(),
            modulation: None,
        }
    }

    pub fn record(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor) -> Result<()> {
        self.record_flagged(rec, x, y, None)
    }

    /// [`Self::record`], raising `flag` when `x` holds a non-finite value.
    pub fn record_flagged(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor, flag: Option<FiniteFlag>) -> Result<()> {
        Ok(kernels::norm_flagged(rec, &self.spec(), x, y, flag)?)
    }
}

/// RMSNorm with a learned `weight`, per row of its input (reshape to norm per head).
pub struct RmsNorm<M: Mode = Live> {
    pub weight: M::Gpu,
    pub eps: f32,
}

impl<M: Mode> RmsNorm<M> {
    pub fn new(w: &impl Weights<Mode = M>, len: usize, eps: f32) -> Result<RmsNorm<M>> {
        Ok(RmsNorm { weight: w.f32("weight", &[len])?, eps })
    }
}

impl RmsNorm {
    /// The norm as a kernel description (to fuse it into the next layer's GEMM).
    pub fn spec(&self) -> Norm<'_> {
        Norm { kind: NormKind::Rms, eps: self.eps, weight: Some(&self.weight), bias: None, modulation: None }
    }

    pub fn record(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor) -> Result<()> {
        self.record_flagged(rec, x, y, None)
    }

    /// [`Self::record`], raising `flag` when `x` holds a non-finite value.
    pub fn record_flagged(&self, rec: &mut Recorder, x: &Tensor, y: &Tensor, flag: Option<FiniteFlag>) -> Result<()> {
        Ok(kernels::norm_flagged(rec, &self.spec(), x, y, flag)?)
    }

    /// The norm applied to each `width`-wide slice of the rows (q_norm / k_norm per head).
    pub fn record_per(&self, rec: &mut Recorder, width: usize, x: &Tensor, y: &Tensor) -> Result<()> {
        let per = |t: &Tensor| t.reshape(&[t.len() / width, width]);
        self.record(rec, &per(x)?, &per(y)?)
    }
}

/// Which half of the modulation vector is the scale.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModulationOrder {
    /// `scale | shift` (the DiT blocks' `norm1`).
    ScaleShift,
    /// `shift | scale` (the DiT's output `proj_out_1`).
    ShiftScale,
}

/// An affine-free LayerNorm modulated as `norm(x)·(1 + scale) + shift`, where `linear` maps the
/// conditioning (silu of the timestep embedding) to the 2·d modulation vector.
pub struct AdaLayerNorm<M: Mode = Live> {
    pub linear: Linear<M>,
    pub order: ModulationOrder,
    pub eps: f32,
}

impl<M: Mode> AdaLayerNorm<M> {
    /// `w` scopes the linear layer (`norm1.linear`, `proj_out_1`), from `cond` to 2·`width`.
    pub fn new(
        w: &impl Weights<Mode = M>,
        width: usize,
        cond: usize,
        order: ModulationOrder,
        eps: f32,
    ) -> Result<AdaLayerNorm<M>> {
        Ok(AdaLayerNorm { linear: Linear::biased(w, 2 * width, cond)?, order, eps })
    }
}

impl AdaLayerNorm {
    /// The modulation vectors (rows, 2·d) of conditioning rows `cond`: computable ahead of time.
    pub fn modulation(&self, rec: &mut Recorder, cond: &Tensor, out: &Tensor) -> Result<()> {
        self.linear.record(rec, cond, out, Epilogue::NONE)
    }

    /// The (scale, shift) views of a modulation row (rows, 2·d), in this norm's order.
    pub fn scale_shift(&self, modulation: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = modulation.cols() / 2;
        let (first, second) = (modulation.slice_cols(0, d)?, modulation.slice_cols(d, d)?);
        Ok(match self.order {
            ModulationOrder::ScaleShift => (first, second),
            ModulationOrder::ShiftScale => (second, first),
        })
    }

    /// The norm with these (scale, shift) views, as a kernel description (to fuse it into the
    /// next layer's GEMM).
    pub fn spec<'a>(&self, scale: &'a Tensor, shift: &'a Tensor) -> Norm<'a> {
        Norm {
            kind: NormKind::Layer,
            eps: self.eps,
            weight: None,
            bias: None,
            modulation: Some(Modulation { scale, shift }),
        }
    }

    /// `y = norm(x)·(1 + scale) + shift` with `modulation` one row of [`Self::modulation`].
    pub fn record(&self, rec: &mut Recorder, x: &Tensor, modulation: &Tensor, y: &Tensor) -> Result<()> {
        self.record_flagged(rec, x, modulation, y, None)
    }

    /// [`Self::record`], raising `flag` when `x` holds a non-finite value.
    pub fn record_flagged(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        modulation: &Tensor,
        y: &Tensor,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let (scale, shift) = self.scale_shift(modulation)?;
        Ok(kernels::norm_flagged(rec, &self.spec(&scale, &shift), x, y, flag)?)
    }
}
