//! The World Adapter (the project's definition, docs/REFERENCE.md §7): a Perceiver resampler whose K
//! learned queries cross-attend to the VLM sequence, self-attend, and pass a GELU FFN in each of L
//! pre-norm blocks; the normed result is the world tokens W, the action expert's only context.

use crate::error::{ModelError, Result};
use crate::layers::{
    AttentionScratch, BatchRanges, Heads, Input, Keys, LayerNorm, Live, Load, Manifest, Mlp, Mode, MultiHeadAttention,
    Stack, WeightSpec, Weights,
};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, Activation, Batch, Epilogue, FiniteFlag, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::AdapterSizes;
use worldtokens_loader::Checkpoint;

/// One pre-norm block: cross-attention to the (normed) context, self-attention, FFN.
struct Block<M: Mode> {
    norm_query: LayerNorm<M>,
    /// Its weight and bias live in the adapter's `context_norms` stacks.
    norm_context: LayerNorm<M>,
    norm_self: LayerNorm<M>,
    norm_ffn: LayerNorm<M>,
    cross_attn: MultiHeadAttention<M>,
    self_attn: MultiHeadAttention<M>,
    ffn: Mlp<M>,
}

const PROJECTIONS: [&str; 4] = ["q_proj", "k_proj", "v_proj", "o_proj"];

impl<M: Mode> Block<M> {
    /// Block `j`: its context norm and cross-attention K/V go into the shared stacks.
    fn new(
        w: &impl Weights<Mode = M>,
        c: &AdapterSizes,
        context: usize,
        shared: &Shared<M>,
        j: usize,
    ) -> Result<Block<M>> {
        let (d, eps) = (c.hidden_size, c.norm_eps);
        let heads = Heads::split(d, c.num_heads);
        let (norm_at, kv_row) = (j * context, j * 2 * d);
        // Declared in the checkpoint's order (the norms, then the attentions, then the FFN).
        Ok(Block {
            norm_query: LayerNorm::new(&w.pp("norm_query"), d, eps)?,
            norm_context: LayerNorm::new_in(&w.pp("norm_context"), context, eps, &shared.context_norms, norm_at)?,
            norm_self: LayerNorm::new(&w.pp("norm_self"), d, eps)?,
            norm_ffn: LayerNorm::new(&w.pp("norm_ffn"), d, eps)?,
            cross_attn: MultiHeadAttention::cross_attention_in(
                &w.pp("cross_attn"),
                PROJECTIONS,
                d,
                context,
                heads,
                true,
                &shared.cross_kv,
                kv_row,
            )?,
            self_attn: MultiHeadAttention::self_attention(&w.pp("self_attn"), PROJECTIONS, d, heads, true)?,
            ffn: Mlp::new(&w.pp("ffn"), ["fc1", "fc2"], d, c.ffn_size, d, Activation::GeluErf)?,
        })
    }
}

/// What every block's cross-attention reads of the one context, in buffers the blocks share so
/// all of it is one batched GEMM: the context norms' weights and biases (block j's from element
/// j·d_h) and the K | V projections (block j's from row j·2d).
struct Shared<M: Mode> {
    context_norms: (M::Gpu, M::Gpu),
    cross_kv: Stack<M>,
}

/// The adapter's intermediate tensors for one context length.
struct Scratch {
    /// (B·K, d) the queries' residual stream, K rows per observation.
    queries: Tensor,
    attention: AttentionScratch,
    /// (context rows, L·2d): every block's k | v of the context, block j's from column j·2d.
    cross_kv: Tensor,
    ffn: Tensor,
}

impl Scratch {
    /// For `batch` observations: their queries stacked, B·K rows.
    fn new(e: &Engine, c: &AdapterSizes, context_rows: usize, batch: usize) -> Result<Scratch> {
        let (k, d) = (batch * c.num_queries, c.hidden_size);
        Ok(Scratch {
            queries: e.zeros("adapter.queries", &[k, d])?,
            attention: AttentionScratch::new(e, "adapter", k, &Heads::split(d, c.num_heads))?,
            cross_kv: e.zeros("adapter.cross_kv", &[context_rows, c.num_layers * 2 * d])?,
            ffn: e.zeros("adapter.ffn", &[k, c.ffn_size])?,
        })
    }
}

impl Block<Live> {
    fn record(
        &self,
        rec: &mut Recorder,
        cross_kv: &Tensor,
        masks: &Masks,
        s: &Scratch,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let q = &s.queries;
        // Every norm is fused into the GEMM that reads it; the context's K/V are projected already.
        let keys = Keys::Projected { kv: cross_kv };
        let x = Input::normed(q, self.norm_query.spec(), flag);
        self.cross_attn.record(rec, x, keys, masks.cross, &s.attention, q)?;
        let x = Input::normed(q, self.norm_self.spec(), flag);
        self.self_attn.record(rec, x, Keys::SelfAttention, masks.self_attention, &s.attention, q)?;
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
    shared: Shared<M>,
    blocks: Vec<Block<M>>,
    norm_out: LayerNorm<M>,
}

/// The recorded adapter's inputs and output.
pub struct AdapterIo {
    /// (B·K, d) world tokens, K rows per observation.
    pub world_tokens: Tensor,
}

/// A batch's attention masks: each observation's queries see only its own context rows (and
/// never padded ones) and only each other.
struct Masks<'a> {
    cross: Mask<'a>,
    self_attention: Mask<'a>,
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
        let layers = cfg.num_layers;
        let shared = Shared {
            context_norms: (
                w.arena("blocks.norm_context.weight", layers * context_size, None)?,
                w.arena("blocks.norm_context.bias", layers * context_size, None)?,
            ),
            cross_kv: Stack::new(w, "blocks.cross_attn.kv", layers * 2 * d, context_size, true)?,
        };
        let queries = w.f32("queries", &[cfg.num_queries, d])?;
        let blocks = (0..layers)
            .map(|j| Block::new(&w.pp(format!("blocks.{j}")), cfg, context_size, &shared, j))
            .collect::<Result<_>>()?;
        Ok(WorldAdapter {
            cfg: cfg.clone(),
            context_size,
            queries,
            shared,
            blocks,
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
        self.record_checked(rec, context, key_mask, 1, None)
    }

    /// [`Self::record`] for `batch` observations whose contexts are stacked in `context` (an equal
    /// block of rows each), raising `flag` when a norm of the adapter reads a non-finite value.
    pub fn record_checked(
        &self,
        rec: &mut Recorder,
        context: &Tensor,
        key_mask: Option<&Tensor>,
        batch: usize,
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
        if batch == 0 || !context.rows().is_multiple_of(batch) {
            return Err(ModelError::Input(format!(
                "a batch of {batch} observations cannot split the {} context rows evenly",
                context.rows()
            )));
        }
        let k = self.cfg.num_queries;
        let s = Scratch::new(e, &self.cfg, context.rows(), batch)?;
        let world_tokens = e.zeros("adapter.world_tokens", &[batch * k, self.cfg.hidden_size])?;
        // Each observation's queries attend to each other and to its own context rows.
        let ranges = BatchRanges::new(batch, k, context.rows() / batch);
        let masks = Masks {
            cross: Mask { key_mask, ranges: ranges.cross.as_deref(), ..Mask::default() },
            self_attention: Mask { ranges: ranges.self_attention.as_deref(), ..Mask::default() },
        };
        rec.region("adapter");
        for b in 0..batch {
            worldtokens_engine::kernels::copy(rec, &self.queries, &s.queries.slice_rows(b * k, k)?)?;
        }
        self.cross_kv(rec, context, &s.cross_kv, flag)?;
        let width = 2 * self.cfg.hidden_size;
        for (j, b) in self.blocks.iter().enumerate() {
            b.record(rec, &s.cross_kv.slice_cols(j * width, width)?, &masks, &s, flag)?;
        }
        self.norm_out.record_flagged(rec, &s.queries, &world_tokens, flag)?;
        Ok(AdapterIo { world_tokens })
    }
}

impl WorldAdapter {
    /// Every block's K | V of its normed context into `kv` (context rows, L·2d): one batched GEMM
    /// (batch j reads block j's norm and projection) where the stacked weights fit one binding,
    /// else one GEMM per block.
    fn cross_kv(&self, rec: &mut Recorder, context: &Tensor, kv: &Tensor, flag: Option<FiniteFlag>) -> Result<()> {
        let (width, layers) = (2 * self.cfg.hidden_size, self.blocks.len());
        let e = rec.engine();
        let fits = [&self.shared.cross_kv.weight].iter().all(|t| e.fits_one_binding(t));
        if fits && layers > 0 {
            let b0 = &self.blocks[0];
            let proj = b0.cross_attn.kv.as_ref().expect("cross-attention has K/V");
            let batch = Batch { count: layers, x: 0, w_rows: width, y: width, bias: width, norm: self.context_size };
            let norm = b0.norm_context.spec();
            let kv = kv.slice_cols(0, width)?;
            kernels::Linear {
                bias: proj.bias.as_ref(),
                norm: Some((&norm, flag)),
                batch: Some(batch),
                ..kernels::Linear::new(context, &proj.weight, &kv)
            }
            .record(rec)?;
            return Ok(());
        }
        for (j, b) in self.blocks.iter().enumerate() {
            let input = Input::normed(context, b.norm_context.spec(), flag);
            b.cross_attn.project_kv(rec, input, &kv.slice_cols(j * width, width)?)?;
        }
        Ok(())
    }
}

/// Every `world_adapter.*` tensor for these sizes reading `context_size`-wide VLM features, in
/// checkpoint order: what loading expects, what synthesis writes, what conversion keeps.
pub fn manifest(cfg: &AdapterSizes, context_size: usize) -> Result<Vec<WeightSpec>> {
    Manifest::collect(|m| WorldAdapter::new(&m.pp("world_adapter"), cfg, context_size))
}
