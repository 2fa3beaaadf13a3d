//! Multi-head attention with separate q / k / v / o projections: self-attention, cross-attention
//! to a context, or attention to K/V projected ahead of time (the DiT's cached encoder K/V).
//! Grouped-query heads share K/V heads; the mask (causal, segments, padded keys) is the caller's.

use super::linear::{Input, Linear, Stack};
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
            prep: None,
            kernel: None,
        }
    }

    pub fn q_width(&self) -> usize {
        self.heads * self.head_dim
    }

    pub fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
}

/// The key ranges that keep a batch's observations apart in attention: `batch` blocks of
/// `queries` query rows, block i seeing only its own `queries` rows in self-attention and only its
/// own `keys` rows of the context in cross-attention. `None` for a batch of one, whose masks need
/// no ranges (so its graph is the one an unbatched step records).
pub struct BatchRanges {
    pub self_attention: Option<Vec<(usize, usize)>>,
    pub cross: Option<Vec<(usize, usize)>>,
}

impl BatchRanges {
    pub fn new(batch: usize, queries: usize, keys: usize) -> BatchRanges {
        if batch <= 1 {
            return BatchRanges { self_attention: None, cross: None };
        }
        let cross = (0..batch).flat_map(|i| std::iter::repeat_n((i * keys, (i + 1) * keys), queries)).collect();
        BatchRanges { self_attention: Some(Mask::segments(&vec![queries; batch])), cross: Some(cross) }
    }
}

/// Where the keys and values come from.
pub enum Keys<'a> {
    /// Projected from the queries' own (normed) input, with the queries (q | k | v in one GEMM).
    SelfAttention,
    /// Projected from `context` (cross-attention, its norm fused) into `kv` (context rows, k | v).
    Context { context: Input<'a>, kv: &'a Tensor },
    /// Already projected (by [`MultiHeadAttention::project_kv`]): (context rows, k | v).
    Projected { kv: &'a Tensor },
}

/// The projections, named by the checkpoint's scopes (`q_proj`… or `to_q`…). Projections that
/// read the same input are stacked into one matrix so one GEMM computes them: q | k | v for
/// self-attention, k | v of the context for cross-attention.
pub struct MultiHeadAttention<M: Mode = Live> {
    /// Self-attention: q | k | v. Cross-attention: q.
    pub q: Linear<M>,
    /// Cross-attention: k | v of the context. Self-attention: none (they are in `q`).
    pub kv: Option<Linear<M>>,
    pub o: Linear<M>,
    pub heads: Heads,
}

/// Per-row scratch of one attention layer: the projected q | k | v (cross-attention uses the q
/// columns only) and the attention output before `o`.
pub struct AttentionScratch {
    pub qkv: Tensor,
    pub out: Tensor,
}

impl AttentionScratch {
    pub fn new(e: &Engine, name: &str, rows: usize, heads: &Heads) -> Result<AttentionScratch> {
        let (qw, kvw) = (heads.q_width(), heads.kv_width());
        Ok(AttentionScratch {
            qkv: e.zeros(&format!("{name}.qkv"), &[rows, qw + 2 * kvw])?,
            out: e.zeros(&format!("{name}.attention"), &[rows, qw])?,
        })
    }
}

impl Heads {
    /// The (q, k, v) column views of a q | k | v tensor.
    pub fn split_qkv(&self, qkv: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (qw, kvw) = (self.q_width(), self.kv_width());
        Ok((qkv.slice_cols(0, qw)?, qkv.slice_cols(qw, kvw)?, qkv.slice_cols(qw + kvw, kvw)?))
    }

    /// The (k, v) column views of a k | v tensor.
    pub fn split_kv(&self, kv: &Tensor) -> Result<(Tensor, Tensor)> {
        let kvw = self.kv_width();
        Ok((kv.slice_cols(0, kvw)?, kv.slice_cols(kvw, kvw)?))
    }
}

impl<M: Mode> MultiHeadAttention<M> {
    /// Self-attention under the scopes `names` = [q, k, v, o] of `w`, on `width` features.
    pub fn self_attention(
        w: &impl Weights<Mode = M>,
        names: [&str; 4],
        width: usize,
        heads: Heads,
        bias: bool,
    ) -> Result<MultiHeadAttention<M>> {
        let (qw, kvw) = (heads.q_width(), heads.kv_width());
        Ok(MultiHeadAttention {
            q: Linear::stacked(w, &names[..3], &[qw, kvw, kvw], width, bias)?,
            kv: None,
            o: Linear::new(&w.pp(names[3]), width, &[qw], bias)?,
            heads,
        })
    }

    /// Cross-attention under the scopes `names` = [q, k, v, o] of `w`: queries from `width`
    /// features, keys and values from `kv_in`.
    pub fn cross_attention(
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
            kv: Some(Linear::stacked(w, &names[1..3], &[kvw, kvw], kv_in, bias)?),
            o: Linear::new(&w.pp(names[3]), width, &[qw], bias)?,
            heads,
        })
    }
}

impl<M: Mode> MultiHeadAttention<M> {
    /// [`Self::cross_attention`] with k | v written into rows `row..` of `kv`, a stack several
    /// blocks share, so every block's K/V of one context is one GEMM.
    #[allow(clippy::too_many_arguments)]
    pub fn cross_attention_in(
        w: &impl Weights<Mode = M>,
        names: [&str; 4],
        width: usize,
        kv_in: usize,
        heads: Heads,
        bias: bool,
        kv: &Stack<M>,
        row: usize,
    ) -> Result<MultiHeadAttention<M>> {
        let (qw, kvw) = (heads.q_width(), heads.kv_width());
        Ok(MultiHeadAttention {
            q: Linear::new(&w.pp(names[0]), qw, &[width], bias)?,
            kv: Some(Linear::stacked_in(w, &names[1..3], &[kvw, kvw], kv_in, kv, row)?),
            o: Linear::new(&w.pp(names[3]), width, &[qw], bias)?,
            heads,
        })
    }
}

impl MultiHeadAttention {
    /// K | V of `context` into `kv` (context rows, 2·kv_width): cross-attention only.
    pub fn project_kv(&self, rec: &mut Recorder, context: Input, kv: &Tensor) -> Result<()> {
        let proj = self.kv.as_ref().ok_or_else(|| {
            crate::error::ModelError::Input("project_kv on a self-attention layer (its k and v are in q)".into())
        })?;
        proj.record_input(rec, context, kv, Epilogue::NONE)
    }

    /// `residual += o(attention(q(x), K, V))`, x's norm fused into the q (or q | k | v) GEMM.
    pub fn record(
        &self,
        rec: &mut Recorder,
        x: Input,
        keys: Keys,
        mask: Mask,
        s: &AttentionScratch,
        residual: &Tensor,
    ) -> Result<()> {
        let (q, k, v) = match keys {
            Keys::SelfAttention => {
                self.q.record_input(rec, x, &s.qkv, Epilogue::NONE)?;
                self.heads.split_qkv(&s.qkv)?
            }
            Keys::Context { context, kv } => {
                let q = s.qkv.slice_cols(0, self.heads.q_width())?;
                self.q.record_input(rec, x, &q, Epilogue::NONE)?;
                self.project_kv(rec, context, kv)?;
                let (k, v) = self.heads.split_kv(kv)?;
                (q, k, v)
            }
            Keys::Projected { kv } => {
                // K/V are ready: the engine may project the queries inside the attention kernel.
                let q = s.qkv.slice_cols(0, self.heads.q_width())?;
                let (k, v) = self.heads.split_kv(kv)?;
                let bias = self.q.bias.as_ref();
                if let Some(bias) = bias {
                    let proj =
                        kernels::QProj { x: x.x, norm: x.norm, flag: x.flag, weight: &self.q.weight, bias, q: &q };
                    kernels::attention_projected(rec, &self.heads.spec(mask), &proj, &k, &v, &s.out)?;
                    return self.o.record(rec, &s.out, residual, Epilogue::RESIDUAL);
                }
                self.q.record_input(rec, x, &q, Epilogue::NONE)?;
                (q, k, v)
            }
        };
        kernels::attention(rec, &self.heads.spec(mask), &q, &k, &v, &s.out)?;
        self.o.record(rec, &s.out, residual, Epilogue::RESIDUAL)
    }
}
