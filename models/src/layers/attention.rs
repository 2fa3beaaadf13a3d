//! Multi-head attention with separate q / k / v / o projections: self-attention, cross-attention
//! to a context, or attention to K/V projected ahead of time (the DiT's cached encoder K/V).
//! Grouped-query heads share K/V heads; the mask (causal, segments, padded keys) is the caller's.

use super::linear::Linear;
use super::weights::{Live, Mode, Weights};
use crate::error::Result;
use worldtokens_engine::kernels::{self, Epilogue, Mask};
use worldtokens_engine::{Engine, Recorder, Tensor};

/// Head layout: `heads` query heads of `head_dim`, sharing `kv_heads` K/V heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heads {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl Heads {
    /// `heads` heads splitting `width`, no grouping.
    pub fn split(width: usize, heads: usize) -> Heads {
        Heads { heads, kv_heads: heads, head_dim: width / heads }
    }

    /// The kernel's description with the usual 1/√head_dim scale.
    pub fn spec<'a>(&self, mask: Mask<'a>) -> kernels::Attention<'a> {
        kernels::Attention {
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
            scale: 1.0 / (self.head_dim as f32).sqrt(),
            mask,
        }
    }

    pub fn q_width(&self) -> usize {
        self.heads * self.head_dim
    }

    pub fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
}

/// Where the keys and values come from.
pub enum Keys<'a> {
    /// Projected from the queries' own (normed) input.
    SelfAttention,
    /// Projected from `context` (cross-attention) into `k` and `v` (context rows).
    Context { context: &'a Tensor, k: &'a Tensor, v: &'a Tensor },
    /// Already projected (by [`MultiHeadAttention::project_kv`]).
    Projected { k: &'a Tensor, v: &'a Tensor },
}

/// The four projections, named by the checkpoint's scopes (`q_proj`… or `to_q`…).
pub struct MultiHeadAttention<M: Mode = Live> {
    pub q: Linear<M>,
    pub k: Linear<M>,
    pub v: Linear<M>,
    pub o: Linear<M>,
    pub heads: Heads,
}

/// Per-row scratch of one attention layer: the projected q, the self-attention's K/V (rows of
/// the input) and the attention output before `o`.
pub struct AttentionScratch {
    pub q: Tensor,
    pub k: Tensor,
    pub v: Tensor,
    pub out: Tensor,
}

impl AttentionScratch {
    pub fn new(e: &Engine, name: &str, rows: usize, heads: &Heads) -> Result<AttentionScratch> {
        let (qw, kvw) = (heads.q_width(), heads.kv_width());
        Ok(AttentionScratch {
            q: e.zeros(&format!("{name}.q"), &[rows, qw])?,
            k: e.zeros(&format!("{name}.k"), &[rows, kvw])?,
            v: e.zeros(&format!("{name}.v"), &[rows, kvw])?,
            out: e.zeros(&format!("{name}.attention"), &[rows, qw])?,
        })
    }
}

impl<M: Mode> MultiHeadAttention<M> {
    /// Projections under the scopes `names` = [q, k, v, o] of `w`: queries from `width`, keys and
    /// values from `kv_in` features, the output back to `width`.
    pub fn new(
        w: &impl Weights<Mode = M>,
        names: [&str; 4],
        width: usize,
        kv_in: usize,
        heads: Heads,
        bias: bool,
    ) -> Result<MultiHeadAttention<M>> {
        let (qw, kvw) = (heads.q_width(), heads.kv_width());
        Ok(MultiHeadAttention {
            q: Linear::new(&w.pp(names[0]), qw, &[width], bias)?,
            k: Linear::new(&w.pp(names[1]), kvw, &[kv_in], bias)?,
            v: Linear::new(&w.pp(names[2]), kvw, &[kv_in], bias)?,
            o: Linear::new(&w.pp(names[3]), width, &[qw], bias)?,
            heads,
        })
    }
}

impl MultiHeadAttention {
    /// K and V of `context`.
    pub fn project_kv(&self, rec: &mut Recorder, context: &Tensor, k: &Tensor, v: &Tensor) -> Result<()> {
        self.k.record(rec, context, k, Epilogue::NONE)?;
        self.v.record(rec, context, v, Epilogue::NONE)
    }

    /// `residual += o(attention(q(x), K, V))`, `x` already normed.
    pub fn record(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        keys: Keys,
        mask: Mask,
        s: &AttentionScratch,
        residual: &Tensor,
    ) -> Result<()> {
        self.q.record(rec, x, &s.q, Epilogue::NONE)?;
        let (k, v) = match keys {
            Keys::SelfAttention => {
                self.project_kv(rec, x, &s.k, &s.v)?;
                (&s.k, &s.v)
            }
            Keys::Context { context, k, v } => {
                self.project_kv(rec, context, k, v)?;
                (k, v)
            }
            Keys::Projected { k, v } => (k, v),
        };
        kernels::attention(rec, &self.heads.spec(mask), &s.q, k, v, &s.out)?;
        self.o.record(rec, &s.out, residual, Epilogue::RESIDUAL)
    }
}
