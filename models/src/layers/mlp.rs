//! Feed-forward blocks: the two-layer MLP with an activation between, and SwiGLU.

use super::linear::{Input, Linear};
use super::weights::{Live, Mode, Weights};
use crate::error::Result;
use worldtokens_engine::kernels::{Activation, Epilogue};
use worldtokens_engine::{Recorder, Tensor};

/// `y (+)= fc2(act(fc1(x)))`; the two layers keep the names their checkpoint scopes give them.
pub struct Mlp<M: Mode = Live> {
    pub fc1: Linear<M>,
    pub fc2: Linear<M>,
    pub act: Activation,
}

impl<M: Mode> Mlp<M> {
    /// `fc1` and `fc2` under the scopes `up` and `down` of `w` (e.g. `linear_fc1` / `linear_fc2`,
    /// `net.0.proj` / `net.2`), with biases.
    pub fn new(
        w: &impl Weights<Mode = M>,
        names: [&str; 2],
        width: usize,
        hidden: usize,
        out: usize,
        act: Activation,
    ) -> Result<Mlp<M>> {
        Ok(Mlp {
            fc1: Linear::biased(&w.pp(names[0]), hidden, width)?,
            fc2: Linear::biased(&w.pp(names[1]), out, hidden)?,
            act,
        })
    }
}

impl Mlp {
    /// `mid` is the (rows, hidden) scratch; `ep` is the second layer's epilogue (RESIDUAL adds
    /// the output into `y`).
    pub fn record(&self, rec: &mut Recorder, x: &Tensor, mid: &Tensor, y: &Tensor, ep: Epilogue) -> Result<()> {
        self.record_input(rec, Input::plain(x), mid, y, ep)
    }

    /// [`Self::record`] of an [`Input`] (its norm fused into fc1).
    pub fn record_input(&self, rec: &mut Recorder, x: Input, mid: &Tensor, y: &Tensor, ep: Epilogue) -> Result<()> {
        self.fc1.record_input(rec, x, mid, Epilogue::act(self.act))?;
        self.fc2.record(rec, mid, y, ep)
    }
}

/// `y += down(silu(gate(x)) · up(x))` (Qwen3's MLP, no biases). Gate and up read the same input,
/// so they are stacked into one matrix and the product is the GEMM's epilogue.
pub struct SwiGlu<M: Mode = Live> {
    /// gate_proj | up_proj.
    pub gate_up: Linear<M>,
    pub down_proj: Linear<M>,
}

impl<M: Mode> SwiGlu<M> {
    pub fn new(w: &impl Weights<Mode = M>, width: usize, intermediate: usize) -> Result<SwiGlu<M>> {
        Ok(SwiGlu {
            gate_up: Linear::stacked(w, &["gate_proj", "up_proj"], &[intermediate, intermediate], width, false)?,
            down_proj: Linear::plain(&w.pp("down_proj"), width, intermediate)?,
        })
    }
}

impl SwiGlu {
    /// Adds the MLP's output into the residual stream `y`; `product` is the (rows, intermediate)
    /// scratch.
    pub fn record(&self, rec: &mut Recorder, x: Input, product: &Tensor, y: &Tensor) -> Result<()> {
        self.gate_up.record_input(rec, x, product, Epilogue::SWIGLU)?;
        self.down_proj.record(rec, product, y, Epilogue::RESIDUAL)
    }
}
