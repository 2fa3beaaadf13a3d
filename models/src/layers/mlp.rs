//! Feed-forward blocks: the two-layer MLP with an activation between, and SwiGLU.

use super::linear::Linear;
use super::weights::{Live, Mode, Weights};
use crate::error::Result;
use worldtokens_engine::kernels::{self, Activation, Epilogue};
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
        self.fc1.record(rec, x, mid, Epilogue::act(self.act))?;
        self.fc2.record(rec, mid, y, ep)
    }
}

/// `y += down(silu(gate(x)) · up(x))` (Qwen3's MLP, no biases).
pub struct SwiGlu<M: Mode = Live> {
    pub gate_proj: Linear<M>,
    pub up_proj: Linear<M>,
    pub down_proj: Linear<M>,
}

/// The (rows, intermediate) scratch of a [`SwiGlu`].
pub struct SwiGluScratch {
    pub gate: Tensor,
    pub up: Tensor,
    pub product: Tensor,
}

impl<M: Mode> SwiGlu<M> {
    pub fn new(w: &impl Weights<Mode = M>, width: usize, intermediate: usize) -> Result<SwiGlu<M>> {
        Ok(SwiGlu {
            gate_proj: Linear::plain(&w.pp("gate_proj"), intermediate, width)?,
            up_proj: Linear::plain(&w.pp("up_proj"), intermediate, width)?,
            down_proj: Linear::plain(&w.pp("down_proj"), width, intermediate)?,
        })
    }
}

impl SwiGlu {
    /// Adds the MLP's output into the residual stream `y`.
    pub fn record(&self, rec: &mut Recorder, x: &Tensor, s: &SwiGluScratch, y: &Tensor) -> Result<()> {
        self.gate_proj.record(rec, x, &s.gate, Epilogue::NONE)?;
        self.up_proj.record(rec, x, &s.up, Epilogue::NONE)?;
        kernels::swiglu(rec, &s.gate, &s.up, &s.product)?;
        self.down_proj.record(rec, &s.product, y, Epilogue::RESIDUAL)
    }
}
