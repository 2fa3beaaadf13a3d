//! The World Adapter (the project's definition, docs/REFERENCE.md §7): a Perceiver resampler whose K
//! learned queries cross-attend to the VLM sequence, self-attend, and pass a GELU FFN in each of L
//! pre-norm blocks; the normed result is the world tokens W, the action expert's only context.

use crate::error::{ModelError, Result};
use crate::layers::{
    AttentionScratch, Heads, Input, Keys, LayerNorm, Live, Load, Manifest, Mlp, Mode, MultiHeadAttention, WeightSpec,
    Weights,
};
use std::sync::Arc;
use worldtokens_engine::kernels::{Activation, Epilogue, FiniteFlag, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::AdapterSizes;
use worldtokens_loader::Checkpoint;

/// One pre-norm block: cross-attention to the (normed) context, self-attention, FFN.
struct Block<M: Mode> {
    norm_query: LayerNorm<M>,
    norm_context: LayerNorm<M>,
    norm_self: LayerNorm<M>,
    norm_ffn: LayerNorm<M>,
    cross_attn: MultiHeadAttention<M>,
    self_attn: MultiHeadAttention<M>,
    ffn: Mlp<M>,
}

const PROJECTIONS: [&str; 4] = ["q_proj", "k_proj", "v_proj", "o_proj"];

impl<M: Mode> Block<M> {
    fn new(w: &impl Weights<Mode = M>, c: &AdapterSizes, context: usize) -> Result<Block<M>> {
        let (d, eps) = (c.hidden_size, c.norm_eps);
        let heads = Heads::split(d, c.num_heads);
        // Declared in the checkpoint's order (the norms, then the attentions, then the FFN).
        Ok(Block {
            norm_query: LayerNorm::new(&w.pp("norm_query"), d, eps)?,
            norm_context: LayerNorm::new(&w.pp("norm_context"), context, eps)?,
            norm_self: LayerNorm::new(&w.pp("norm_self"), d, eps)?,
            norm_ffn: LayerNorm::new(&w.pp("norm_ffn"), d, eps)?,
            cross_attn: MultiHeadAttention::cross_attention(&w.pp("cross_attn"), PROJECTIONS, d, context, heads, true)?,
            self_attn: MultiHeadAttention::self_attention(&w.pp("self_attn"), PROJECTIONS, d, heads, true)?,
            ffn: Mlp::new(&w.pp("ffn"), ["fc1", "fc2"], d, c.ffn_size, d, Activation::GeluErf)?,
        })
    }
}

/// The adapter's intermediate tensors for one context length.
struct Scratch {
    /// (K, d) the queries' residual stream.
    queries: Tensor,
    attention: AttentionScratch,
    /// (context rows, k | v) of the cross-attention.
    cross_kv: Tensor,
    ffn: Tensor,
}

impl Scratch {
    fn new(e: &Engine, c: &AdapterSizes, context_rows: usize) -> Result<Scratch> {
        let (k, d) = (c.num_queries, c.hidden_size);
        Ok(Scratch {
            queries: e.zeros("adapter.queries", &[k, d])?,
            attention: AttentionScratch::new(e, "adapter", k, &Heads::split(d, c.num_heads))?,
            cross_kv: e.zeros("adapter.cross_kv", &[context_rows, 2 * d])?,
            ffn: e.zeros("adapter.ffn", &[k, c.ffn_size])?,
        })
    }
}

impl Block<Live> {
    fn record(
        &self,
        rec: &mut Recorder,
        context: &Tensor,
        key_mask: Option<&Tensor>,
        s: &Scratch,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let q = &s.queries;
        // Every norm is fused into the GEMM that reads it.
        let context = Input::normed(context, self.norm_context.spec(), flag);
        let keys = Keys::Context { context, kv: &s.cross_kv };
        let padded = Mask { key_mask, ..Mask::default() };
        let x = Input::normed(q, self.norm_query.spec(), flag);
        self.cross_attn.record(rec, x, keys, padded, &s.attention, q)?;
        let x = Input::normed(q, self.norm_self.spec(), flag);
        self.self_attn.record(rec, x, Keys::SelfAttention, Mask::default(), &s.attention, q)?;
        let x = Input::normed(q, self.norm_ffn.spec(), flag);
        self.ffn.record_input(rec, x, &s.ffn, q, Epilogue::RESIDUAL)
    }
}

pub struct WorldAdapter<M: Mode = Live> {
    /// Sizes from `policy_config.json`.
    pub cfg: AdapterSizes,
    /// Width of the VLM features it reads (d_h).
    pub context_size: usize,
    queries: M::Gpu,
    blocks: Vec<Block<M>>,
    norm_out: LayerNorm<M>,
}

/// The recorded adapter's inputs and output.
pub struct AdapterIo {
    /// (K, d) world tokens.
    pub world_tokens: Tensor,
}

impl<M: Mode> WorldAdapter<M> {
    /// The adapter under `w` (`world_adapter`), reading `context_size`-wide VLM features.
    pub fn new(w: &impl Weights<Mode = M>, cfg: &AdapterSizes, context_size: usize) -> Result<WorldAdapter<M>> {
        let d = cfg.hidden_size;
        if cfg.num_heads == 0 || !d.is_multiple_of(cfg.num_heads) {
            return Err(ModelError::Input(format!(
                "world adapter width {d} is not a multiple of {} heads",
                cfg.num_heads
            )));
        }
        Ok(WorldAdapter {
            cfg: cfg.clone(),
            context_size,
            queries: w.f32("queries", &[cfg.num_queries, d])?,
            blocks: (0..cfg.num_layers)
                .map(|j| Block::new(&w.pp(format!("blocks.{j}")), cfg, context_size))
                .collect::<Result<_>>()?,
            norm_out: LayerNorm::new(&w.pp("norm_out"), d, cfg.norm_eps)?,
        })
    }
}

impl WorldAdapter {
    /// Load `world_adapter.*` (matrices in `dtype`, norms, biases and queries in f32).
    /// `context_size` is the width of the VLM features (d_h).
    pub fn load(
        e: &Engine,
        ck: &Arc<Checkpoint>,
        cfg: &AdapterSizes,
        context_size: usize,
        dtype: DType,
    ) -> Result<WorldAdapter> {
        WorldAdapter::new(&Load::new(e, ck, dtype).pp("world_adapter"), cfg, context_size)
    }

    /// Record the adapter reading `context` (S, d_h); `key_mask` (u32 per context row, 0 = padding)
    /// masks padded prompt tokens out of the cross-attention keys.
    pub fn record(&self, rec: &mut Recorder, context: &Tensor, key_mask: Option<&Tensor>) -> Result<AdapterIo> {
        self.record_checked(rec, context, key_mask, None)
    }

    /// [`Self::record`], raising `flag` when a norm of the adapter reads a non-finite value.
    pub fn record_checked(
        &self,
        rec: &mut Recorder,
        context: &Tensor,
        key_mask: Option<&Tensor>,
        flag: Option<FiniteFlag>,
    ) -> Result<AdapterIo> {
        let e = rec.engine();
        if context.cols() != self.context_size {
            return Err(ModelError::Input(format!(
                "the adapter reads {}-wide features but `{}` is {:?}",
                self.context_size,
                context.name(),
                context.shape()
            )));
        }
        let s = Scratch::new(e, &self.cfg, context.rows())?;
        let world_tokens = e.zeros("adapter.world_tokens", &[self.cfg.num_queries, self.cfg.hidden_size])?;
        rec.region("adapter");
        worldtokens_engine::kernels::copy(rec, &self.queries, &s.queries)?;
        for b in &self.blocks {
            b.record(rec, context, key_mask, &s, flag)?;
        }
        self.norm_out.record_flagged(rec, &s.queries, &world_tokens, flag)?;
        Ok(AdapterIo { world_tokens })
    }
}

/// Every `world_adapter.*` tensor for these sizes reading `context_size`-wide VLM features, in
/// checkpoint order: what loading expects, what synthesis writes, what conversion keeps.
pub fn manifest(cfg: &AdapterSizes, context_size: usize) -> Result<Vec<WeightSpec>> {
    Manifest::collect(|m| WorldAdapter::new(&m.pp("world_adapter"), cfg, context_size))
}
