//! The action expert's parts and the flow's buffers: the layers as loaded (`ActionExpert`, its
//! blocks and encoders, declared in checkpoint order), the compile options, the compiled flow's
//! inputs and outputs, and its scratch. The plain flow (`mod.rs`) and the guided flow
//! (`guidance.rs`) both record over them.

use super::guidance::GuidanceIo;
use crate::error::{ModelError, Result};
use crate::layers::{
    AdaLayerNorm, AttentionScratch, Heads, LayerNorm, Linear, Live, Manifest, Mlp, Mode, ModulationOrder,
    MultiHeadAttention, Stack, WeightSpec, Weights,
};
use worldtokens_engine::kernels::{Activation, Mask};
use worldtokens_engine::{Engine, Tensor};
use worldtokens_loader::policy::HeadSizes;

/// One DiT block: AdaLN → attention (cross to the encoder tokens, or self) → plain LN → FFN.
pub(super) struct Block<M: Mode> {
    pub(super) norm1: AdaLayerNorm<M>,
    pub(super) attn1: MultiHeadAttention<M>,
    /// `norm3`, affine-free: the FFN's norm is not modulated.
    pub(super) norm3: LayerNorm<M>,
    pub(super) ff: Mlp<M>,
    pub(super) cross: bool,
}

impl<M: Mode> Block<M> {
    /// Block `index`; a cross-attention block's K/V projection goes into `encoder_kv` (the
    /// stack every cross-attention block shares) from row `kv_row` on.
    pub(super) fn new(
        w: &impl Weights<Mode = M>,
        c: &HeadSizes,
        encoder_dim: usize,
        index: usize,
        encoder_kv: &Stack<M>,
        kv_row: usize,
    ) -> Result<Block<M>> {
        let d = c.hidden_size;
        let cross = is_cross(c, index);
        let kv_in = if cross { encoder_dim } else { d };
        if let Some(shape) = w.shape_of("attn1.to_k.weight") {
            if shape != [d, kv_in] {
                return Err(ModelError::Input(format!(
                    "transformer_blocks.{index}.attn1.to_k is {shape:?} but a {} block needs ({d}, {kv_in}); \
                     set interleave_self_attention to match the checkpoint",
                    if cross { "cross-attention" } else { "self-attention" }
                )));
            }
        }
        let names = ["to_q", "to_k", "to_v", "to_out.0"];
        Ok(Block {
            norm1: AdaLayerNorm::new(&w.pp("norm1.linear"), d, d, ModulationOrder::ScaleShift, 1e-5)?,
            attn1: if cross {
                let heads = Heads::split(d, c.num_heads);
                MultiHeadAttention::cross_attention_in(
                    &w.pp("attn1"),
                    names,
                    d,
                    kv_in,
                    heads,
                    true,
                    encoder_kv,
                    kv_row,
                )?
            } else {
                MultiHeadAttention::self_attention(&w.pp("attn1"), names, d, Heads::split(d, c.num_heads), true)?
            },
            norm3: LayerNorm::no_affine(1e-5),
            ff: Mlp::new(&w.pp("ff"), ["net.0.proj", "net.2"], d, c.ffn_size, d, Activation::GeluTanh)?,
            cross,
        })
    }
}

/// The action encoder: `layer3(swish(layer2([layer1(x), τ])))`.
pub(super) struct ActionEncoder<M: Mode> {
    pub(super) layer1: Linear<M>,
    pub(super) layer2: Linear<M>,
    pub(super) layer3: Linear<M>,
}

pub struct ActionExpert<M: Mode = Live> {
    /// Sizes from `policy_config.json`; even blocks cross-attend and odd ones self-attend unless
    /// `interleave_self_attention` is false (the legacy all-cross DiT).
    pub cfg: HeadSizes,
    /// Width of the encoder tokens (the world tokens, or the VLM features for the baseline).
    pub encoder_dim: usize,
    pub(super) timestep_embedder: Mlp<M>,
    pub(super) transformer_blocks: Vec<Block<M>>,
    /// Every cross-attention block's K | V projection, stacked (block order).
    pub(super) encoder_kv: Stack<M>,
    /// `norm_out` modulated by `proj_out_1` (shift first).
    pub(super) norm_out: AdaLayerNorm<M>,
    pub(super) proj_out_2: Linear<M>,
    pub(super) action_encoder: ActionEncoder<M>,
    pub(super) state_encoder: Option<Mlp<M>>,
    pub(super) action_decoder: Mlp<M>,
    pub(super) future_tokens: M::Gpu,
    pub(super) position_embedding: M::Gpu,
}

/// How to compile the flow loop.
#[derive(Clone, Copy)]
pub struct FlowOptions<'a> {
    /// Euler steps (the policy's `num_inference_steps`, 4 by default).
    pub steps: usize,
    /// Whether a state token is fed (the policy must have a state encoder).
    pub with_state: bool,
    /// Compute the timestep embeddings and modulation vectors once at compile and the encoder K/V
    /// once per control step (the deployed way); `false` recomputes them in every flow step.
    pub cache_conditioning: bool,
    /// u32 per encoder row, 0 = padding, masked out of the cross-attention keys.
    pub encoder_mask: Option<&'a Tensor>,
    /// Observations per control step (at least 1): the encoder holds `batch` observations'
    /// tokens, one block of rows each, and every input and output has `batch` blocks of rows.
    pub batch: usize,
    /// Record the guided flow of real-time chunking (`guidance`: every step's velocity
    /// corrected towards `FlowIo::guidance`'s prefix); batch 1.
    pub guidance: bool,
}

#[derive(Clone)]
pub(super) struct Conditioning {
    /// Per block (rows = buckets, 2·D): scale | shift.
    pub(super) mods: Vec<Tensor>,
    /// (rows, 2·D): shift | scale.
    pub(super) out_mod: Tensor,
    /// (rows·H, D): the action encoder's sinusoid features.
    pub(super) tau: Tensor,
}

/// The compiled control step's inputs and outputs (B = `FlowOptions::batch` blocks of rows each).
pub struct FlowIo {
    /// (B·H, A) initial noise, written before each run.
    pub noise: Tensor,
    /// (B, state_dim) when the policy uses a state.
    pub state: Option<Tensor>,
    /// (B·H, A) normalized actions after the last step.
    pub actions: Tensor,
    /// (B·H, A) velocity of each flow step.
    pub velocities: Vec<Tensor>,
    /// The guided flow's inputs, when it was compiled (`FlowOptions::guidance`).
    pub guidance: Option<GuidanceIo>,
}

/// The flow loop's intermediate tensors (B sequences of T rows; row-wise tensors B·H rows).
pub(super) struct Scratch {
    /// (B·H, A) the integrated sample.
    pub(super) x: Tensor,
    /// (B·T, D) per sequence: state token | future tokens | position rows, written once per
    /// control step.
    pub(super) template: Tensor,
    /// (B·T, D) the DiT's residual stream: per sequence the template rows, then the action rows.
    pub(super) sequence: Tensor,
    pub(super) attention: AttentionScratch,
    pub(super) ffn: Tensor,
    /// (H, 2·D) [layer1(x) | τ_k] per flow step: with cached conditioning τ_k is written once at
    /// compile, so each step only writes layer1's half; without, one buffer, τ_k copied each step.
    pub(super) action_features: Vec<Tensor>,
    /// Whether `action_features` hold their τ_k already (cached conditioning).
    pub(super) tau_written: bool,
    pub(super) action_hidden: Tensor,
    pub(super) output: Tensor,
    pub(super) decoder_hidden: Tensor,
    /// (encoder rows, crosses·2D): every cross-attention block's K | V of the encoder tokens.
    pub(super) encoder_kv_all: Tensor,
    /// Per block, its columns of `encoder_kv_all` (cross-attention blocks only).
    pub(super) encoder_kv: Vec<Option<Tensor>>,
    /// Rows of each sequence before its action rows.
    pub(super) first_action: usize,
    /// Observations (B) and rows per sequence (T).
    pub(super) batch: usize,
    pub(super) t: usize,
    /// With B > 1: the B·H action rows' indices in `sequence` (u32), the state rows' (u32), and
    /// a (B·H, D) buffer the action rows are gathered into and scattered from.
    pub(super) rows: Option<BatchRows>,
}

/// Where a batch's action and state rows sit in its stacked sequences.
pub(super) struct BatchRows {
    pub(super) actions: Tensor,
    pub(super) states: Tensor,
    pub(super) gathered: Tensor,
}

/// The attention masks of a batch: each sequence's self-attention sees its own rows; its
/// cross-attention its own observation's encoder rows (and never padded ones).
pub(super) struct Masks<'a> {
    pub(super) self_attention: Mask<'a>,
    pub(super) cross: Mask<'a>,
}

/// Whether DiT block `index` cross-attends to the encoder tokens (all do without interleaving,
/// else the even ones).
pub(super) fn is_cross(c: &HeadSizes, index: usize) -> bool {
    !c.interleave_self_attention || index.is_multiple_of(2)
}

impl<M: Mode> ActionExpert<M> {
    /// The head under `w` (`action_model`) reading `encoder_dim`-wide encoder tokens; which blocks
    /// cross-attend follows the config and is checked against the `to_k` shapes where they tell
    /// the variants apart. Declared in the checkpoint's order.
    pub fn new(w: &impl Weights<Mode = M>, cfg: &HeadSizes, encoder_dim: usize) -> Result<ActionExpert<M>> {
        let (d, mlp) = (cfg.hidden_size, cfg.mlp_hidden_size);
        if cfg.ffn_size != 4 * d {
            return Err(ModelError::Input(format!("the DiT FFN is 4 × its width ({}), not {}", 4 * d, cfg.ffn_size)));
        }
        if cfg.num_heads == 0 || !d.is_multiple_of(cfg.num_heads) {
            return Err(ModelError::Input(format!("DiT width {d} is not a multiple of {} heads", cfg.num_heads)));
        }
        let m = w.pp("model");
        let t = m.pp("timestep_encoder.timestep_embedder");
        let layer = |name: &str, out: usize, inp: usize| Linear::biased(&w.pp(name), out, inp);
        let timestep_embedder = Mlp::new(&t, ["linear_1", "linear_2"], 256, d, d, Activation::Silu)?;
        // Every cross-attention block's K | V of the encoder tokens in one stack: one GEMM.
        let crosses = (0..cfg.num_layers).filter(|&i| is_cross(cfg, i)).count();
        let encoder_kv = Stack::new(&m, "transformer_blocks.attn1.kv", crosses * 2 * d, encoder_dim, true)?;
        let mut kv_row = 0;
        let mut transformer_blocks = Vec::with_capacity(cfg.num_layers);
        for i in 0..cfg.num_layers {
            let b = Block::new(&m.pp(format!("transformer_blocks.{i}")), cfg, encoder_dim, i, &encoder_kv, kv_row)?;
            kv_row += if b.cross { 2 * d } else { 0 };
            transformer_blocks.push(b);
        }
        Ok(ActionExpert {
            cfg: cfg.clone(),
            encoder_dim,
            timestep_embedder,
            transformer_blocks,
            encoder_kv,
            norm_out: AdaLayerNorm::new(&m.pp("proj_out_1"), d, d, ModulationOrder::ShiftScale, 1e-6)?,
            proj_out_2: Linear::biased(&m.pp("proj_out_2"), cfg.output_dim, d)?,
            action_encoder: ActionEncoder {
                layer1: layer("action_encoder.layer1", d, cfg.action_dim)?,
                layer2: layer("action_encoder.layer2", d, 2 * d)?,
                layer3: layer("action_encoder.layer3", d, d)?,
            },
            state_encoder: match cfg.state_dim {
                0 => None,
                s => Some(Mlp::new(&w.pp("state_encoder"), ["layer1", "layer2"], s, mlp, d, Activation::Relu)?),
            },
            action_decoder: Mlp::new(
                &w.pp("action_decoder"),
                ["layer1", "layer2"],
                cfg.output_dim,
                mlp,
                cfg.action_dim,
                Activation::Relu,
            )?,
            future_tokens: w.f32("future_tokens.weight", &[cfg.num_future_tokens, d])?,
            position_embedding: w.f32("position_embedding.weight", &[cfg.max_seq_len, d])?,
        })
    }
}

/// Every `action_model.*` tensor for these sizes reading `encoder_dim`-wide encoder tokens
/// (docs/REFERENCE.md §11.3), in checkpoint order; the state encoder only when `state_dim > 0`.
pub fn manifest(cfg: &HeadSizes, encoder_dim: usize) -> Result<Vec<WeightSpec>> {
    Manifest::collect(|m| ActionExpert::new(&m.pp("action_model"), cfg, encoder_dim))
}

impl Scratch {
    pub(super) fn new(
        e: &Engine,
        head: &ActionExpert,
        first_action: usize,
        encoder_rows: usize,
        opts: &FlowOptions,
        tau_written: bool,
    ) -> Result<Scratch> {
        let feature_buffers = if tau_written { opts.steps } else { 1 };
        let c = &head.cfg;
        let b = opts.batch;
        let (d, t) = (c.hidden_size, first_action + c.action_horizon);
        let (h, t_len) = (b * c.action_horizon, b * t);
        let z = |name: &str, shape: &[usize]| e.zeros(&format!("flow.{name}"), shape);
        let crosses = head.transformer_blocks.iter().filter(|b| b.cross).count();
        let encoder_kv_all = z("encoder_kv", &[encoder_rows, crosses * 2 * d])?;
        let mut col = 0;
        let mut encoder_kv = Vec::new();
        for b in &head.transformer_blocks {
            encoder_kv.push(if b.cross { Some(encoder_kv_all.slice_cols(col, 2 * d)?) } else { None });
            col += if b.cross { 2 * d } else { 0 };
        }
        Ok(Scratch {
            x: z("x", &[h, c.action_dim])?,
            template: z("template", &[t_len, d])?,
            sequence: z("sequence", &[t_len, d])?,
            attention: AttentionScratch::new(e, "flow", t_len, &Heads::split(d, c.num_heads))?,
            ffn: z("ffn", &[t_len, c.ffn_size])?,
            action_features: (0..feature_buffers)
                .map(|k| z(&format!("action_features.{k}"), &[h, 2 * d]))
                .collect::<Result<_, _>>()?,
            tau_written,
            action_hidden: z("action_hidden", &[h, d])?,
            output: z("output", &[h, c.output_dim])?,
            decoder_hidden: z("decoder_hidden", &[h, c.mlp_hidden_size])?,
            encoder_kv_all,
            encoder_kv,
            first_action,
            batch: b,
            t,
            rows: match b {
                1 => None,
                _ => {
                    let actions: Vec<u32> = (0..b)
                        .flat_map(|i| (0..c.action_horizon).map(move |r| (i * t + first_action + r) as u32))
                        .collect();
                    let states: Vec<u32> = (0..b).map(|i| (i * t) as u32).collect();
                    Some(BatchRows {
                        actions: e.upload_u32("flow.action_rows", &actions)?,
                        states: e.upload_u32("flow.state_rows", &states)?,
                        gathered: z("gathered", &[h, d])?,
                    })
                }
            },
        })
    }

    /// The action rows of the one sequence (batch 1).
    pub(super) fn actions(&self, horizon: usize) -> Result<Tensor> {
        Ok(self.sequence.slice_rows(self.first_action, horizon)?)
    }
}
