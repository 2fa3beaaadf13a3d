//! The Qwen3-VL language model over all prompt tokens in one prefill (docs/REFERENCE.md §6):
//! RMSNorm, q_norm / k_norm, grouped-query causal attention with interleaved MRoPE, SwiGLU, and
//! DeepStack injection into the image positions after the first layers.
//!
//! The token-embedding table stays on the host: its rows are gathered from the memory-mapped
//! checkpoint for each prompt (`embed`), so the 151936-row table never needs a GPU binding.

use crate::error::{ModelError, Result};
use crate::layers::{AttentionScratch, Heads, Input, Live, Load, Mode, MultiHeadAttention, RmsNorm, SwiGlu, Weights};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, FiniteFlag, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::{Checkpoint, TextConfig};

/// Grouped-query causal attention with per-head q/k RMSNorm and interleaved MRoPE.
struct SelfAttn<M: Mode> {
    proj: MultiHeadAttention<M>,
    q_norm: RmsNorm<M>,
    k_norm: RmsNorm<M>,
}

struct Layer<M: Mode> {
    input_layernorm: RmsNorm<M>,
    self_attn: SelfAttn<M>,
    post_attention_layernorm: RmsNorm<M>,
    mlp: SwiGlu<M>,
}

impl<M: Mode> Layer<M> {
    /// Declared in the checkpoint's order.
    fn new(w: &impl Weights<Mode = M>, c: &TextConfig) -> Result<Layer<M>> {
        let (d, hd, eps) = (c.hidden_size, c.head_dim, c.rms_norm_eps as f32);
        let heads = Heads { heads: c.num_attention_heads, kv_heads: c.num_key_value_heads, head_dim: hd };
        let a = w.pp("self_attn");
        Ok(Layer {
            input_layernorm: RmsNorm::new(&w.pp("input_layernorm"), d, eps)?,
            self_attn: SelfAttn {
                proj: MultiHeadAttention::self_attention(
                    &a,
                    ["q_proj", "k_proj", "v_proj", "o_proj"],
                    d,
                    heads,
                    false,
                )?,
                q_norm: RmsNorm::new(&a.pp("q_norm"), hd, eps)?,
                k_norm: RmsNorm::new(&a.pp("k_norm"), hd, eps)?,
            },
            post_attention_layernorm: RmsNorm::new(&w.pp("post_attention_layernorm"), d, eps)?,
            mlp: SwiGlu::new(&w.pp("mlp"), d, c.intermediate_size)?,
        })
    }
}

pub struct Text<M: Mode = Live> {
    pub cfg: TextConfig,
    /// The token table, gathered on the host.
    embed_tokens: M::Host,
    layers: Vec<Layer<M>>,
    norm: RmsNorm<M>,
}

/// The graph's inputs and outputs for one prompt length.
pub struct TextIo {
    /// (S, d) input embeddings (from `Text::embed`), written before each run; image rows are
    /// overwritten on the GPU by the vision tower's output.
    pub embeds: Tensor,
    /// (S, head_dim/2) MRoPE tables (from `positions::mrope_tables`), written before each run.
    pub rope_cos: Tensor,
    pub rope_sin: Tensor,
    /// The residual stream after the last layer, before the final RMSNorm.
    pub hidden_prenorm: Tensor,
    /// After the final RMSNorm.
    pub hidden_normed: Tensor,
    /// With `capture_layers`: the residual stream entering the first layer (embeddings after the
    /// image scatter) and after each layer (DeepStack included), as transformers' hidden_states.
    pub layers: Vec<Tensor>,
}

/// The prompts a prefill runs: `count` sequences of `len` tokens each, stacked row-wise (a batch
/// of observations), each attending causally to itself only.
#[derive(Clone, Copy, Debug)]
pub struct Sequences {
    pub len: usize,
    pub count: usize,
}

/// What the vision tower feeds the language model.
pub struct VisionFeatures<'a> {
    pub image_embeds: &'a Tensor,
    pub deepstack: &'a [Tensor],
    /// Prompt positions of the image tokens, in order (one per image-embedding row), as rows of
    /// the stacked sequences (sequence b's position p is row b·len + p).
    pub positions: &'a [usize],
}

/// The prefill's intermediate tensors for S tokens.
struct Scratch {
    attention: AttentionScratch,
    /// (S, intermediate) the MLP's gated product.
    mlp: Tensor,
}

impl Scratch {
    fn new(e: &Engine, c: &TextConfig, s: usize) -> Result<Scratch> {
        let heads = Heads { heads: c.num_attention_heads, kv_heads: c.num_key_value_heads, head_dim: c.head_dim };
        let z = |name: &str, cols: usize| e.zeros(&format!("text.{name}"), &[s, cols]);
        Ok(Scratch { attention: AttentionScratch::new(e, "text", s, &heads)?, mlp: z("mlp", c.intermediate_size)? })
    }
}

impl SelfAttn<Live> {
    fn record(
        &self,
        rec: &mut Recorder,
        x: Input,
        io: &TextIo,
        s: &Scratch,
        residual: &Tensor,
        ranges: Option<&[(usize, usize)]>,
    ) -> Result<()> {
        let (p, a) = (&self.proj, &s.attention);
        let Heads { heads, kv_heads, head_dim } = p.heads;
        p.q.record_input(rec, x, &a.qkv, kernels::Epilogue::NONE)?;
        // q_norm, k_norm and MRoPE on the adjacent q and k heads: fused into the attention kernel
        // where it can (flash), else one pass before it.
        let qk = a.qkv.slice_cols(0, (heads + kv_heads) * head_dim)?;
        let norm =
            kernels::HeadNorm { q: &self.q_norm.weight, k: &self.k_norm.weight, q_heads: heads, eps: self.q_norm.eps };
        let prep = kernels::QkPrep { qk: &qk, cos: &io.rope_cos, sin: &io.rope_sin, norm: Some(norm) };
        let (q, k, v) = p.heads.split_qkv(&a.qkv)?;
        // Causal within each sequence; sequences of a batch see only themselves.
        let causal = Mask { causal: Some(0), ranges, ..Default::default() };
        let spec = kernels::Attention { prep: Some(prep), ..p.heads.spec(causal) };
        kernels::attention(rec, &spec, &q, &k, &v, &a.out)?;
        p.o.record(rec, &a.out, residual, kernels::Epilogue::RESIDUAL)
    }
}

impl Layer<Live> {
    fn record(
        &self,
        rec: &mut Recorder,
        io: &TextIo,
        s: &Scratch,
        ranges: Option<&[(usize, usize)]>,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let x = &io.hidden_prenorm;
        // Both norms are fused into the GEMMs that read them.
        self.self_attn.record(rec, Input::normed(x, self.input_layernorm.spec(), flag), io, s, x, ranges)?;
        self.mlp.record(rec, Input::normed(x, self.post_attention_layernorm.spec(), flag), &s.mlp, x)
    }
}

impl<M: Mode> Text<M> {
    /// The language model under `w` (`model.language_model`); the embedding table stays in the
    /// checkpoint.
    pub fn new(w: &impl Weights<Mode = M>, cfg: &TextConfig) -> Result<Text<M>> {
        Ok(Text {
            cfg: cfg.clone(),
            embed_tokens: w.host("embed_tokens.weight", &[cfg.vocab_size, cfg.hidden_size])?,
            layers: (0..cfg.num_hidden_layers)
                .map(|l| Layer::new(&w.pp(format!("layers.{l}")), cfg))
                .collect::<Result<_>>()?,
            norm: RmsNorm::new(&w.pp("norm"), cfg.hidden_size, cfg.rms_norm_eps as f32)?,
        })
    }
}

impl Text {
    /// Load `model.language_model.*` (matrices in `dtype`, norms in f32); the embedding table stays
    /// in the mapped checkpoint.
    pub fn load(e: &Engine, ckpt: Arc<Checkpoint>, cfg: &TextConfig, dtype: DType) -> Result<Text> {
        Text::new(&Load::new(e, &ckpt, dtype).pp("model.language_model"), cfg)
    }

    /// Input embeddings of `ids` (S × d, f32), gathered on the host from the mapped table.
    pub fn embed(&self, ids: &[u32]) -> Result<Vec<f32>> {
        let d = self.cfg.hidden_size;
        let t = self.embed_tokens.data()?;
        let eb = t.bytes.len() / (self.cfg.vocab_size * d);
        let mut out = Vec::with_capacity(ids.len() * d);
        for &id in ids {
            let id = id as usize;
            if id >= self.cfg.vocab_size {
                return Err(ModelError::Input(format!(
                    "token id {id} is outside the vocabulary of {}",
                    self.cfg.vocab_size
                )));
            }
            let row = worldtokens_loader::TensorData {
                name: t.name,
                dtype: t.dtype,
                shape: &t.shape[1..],
                bytes: &t.bytes[id * d * eb..(id + 1) * d * eb],
            };
            out.extend(row.to_f32()?);
        }
        Ok(out)
    }

    /// Record the prefill of `seq_len` tokens. With `capture_layers`, every layer's output is kept.
    ///
    /// With `last_layer = Some(n)` the model is truncated after decoder layer n (0-based), so
    /// `hidden_prenorm` is that layer's output (GR00T-style middle-layer features) and
    /// `hidden_normed` its final-RMSNorm.
    pub fn record(
        &self,
        rec: &mut Recorder,
        seq_len: usize,
        vision: Option<VisionFeatures>,
        capture_layers: bool,
        last_layer: Option<usize>,
    ) -> Result<TextIo> {
        self.record_checked(rec, Sequences { len: seq_len, count: 1 }, vision, capture_layers, last_layer, None)
    }

    /// [`Self::record`], raising `flag` when a norm of the model reads a non-finite value (the
    /// last one reads the features the policy takes).
    pub fn record_checked(
        &self,
        rec: &mut Recorder,
        sequences: Sequences,
        vision: Option<VisionFeatures>,
        capture_layers: bool,
        last_layer: Option<usize>,
        flag: Option<FiniteFlag>,
    ) -> Result<TextIo> {
        let layers_run = match last_layer {
            Some(n) if n >= self.layers.len() => {
                return Err(ModelError::Input(format!(
                    "layer {n} requested but the model has {} layers",
                    self.layers.len()
                )))
            }
            Some(n) => n + 1,
            None => self.layers.len(),
        };
        let e = rec.engine();
        let (s, d, hd) = (sequences.len * sequences.count, self.cfg.hidden_size, self.cfg.head_dim);
        let ranges = match sequences.count {
            0 | 1 => None,
            n => Some(kernels::Mask::segments(&vec![sequences.len; n])),
        };
        let mut io = TextIo {
            embeds: e.zeros("text.embeds", &[s, d])?,
            rope_cos: e.zeros("text.rope.cos", &[s, hd / 2])?,
            rope_sin: e.zeros("text.rope.sin", &[s, hd / 2])?,
            hidden_prenorm: e.zeros("text.hidden", &[s, d])?,
            hidden_normed: e.zeros("text.hidden_normed", &[s, d])?,
            layers: Vec::new(),
        };
        let scratch = Scratch::new(e, &self.cfg, s)?;
        let slots = match &vision {
            Some(vf) => Some(self.image_slots(e, vf)?),
            None => None,
        };
        let capture = |rec: &mut Recorder, io: &mut TextIo, name: String| -> Result<()> {
            if capture_layers {
                let t = e.zeros(&name, &[s, d])?;
                kernels::copy(rec, &io.hidden_prenorm, &t)?;
                io.layers.push(t);
            }
            Ok(())
        };

        rec.region("text");
        kernels::copy(rec, &io.embeds, &io.hidden_prenorm)?;
        if let (Some(vf), Some(slots)) = (&vision, &slots) {
            kernels::scatter_rows(rec, vf.image_embeds, slots, &io.hidden_prenorm, false)?;
        }
        capture(rec, &mut io, "text.hidden.0".into())?;
        for (l, layer) in self.layers.iter().enumerate().take(layers_run) {
            layer.record(rec, &io, &scratch, ranges.as_deref(), flag)?;
            // DeepStack: the l-th tap's features are added into the image rows after layer l.
            if let (Some(vf), Some(slots)) = (&vision, &slots) {
                if let Some(ds) = vf.deepstack.get(l) {
                    kernels::scatter_rows(rec, ds, slots, &io.hidden_prenorm, true)?;
                }
            }
            capture(rec, &mut io, format!("text.hidden.{}", l + 1))?;
        }
        self.norm.record_flagged(rec, &io.hidden_prenorm, &io.hidden_normed, flag)?;
        Ok(io)
    }

    /// The image tokens' prompt positions as a GPU index list, checked against the features.
    fn image_slots(&self, e: &Engine, vf: &VisionFeatures) -> Result<Tensor> {
        if vf.positions.len() != vf.image_embeds.rows() {
            return Err(ModelError::Input(format!(
                "{} image tokens in the prompt but {} image embeddings",
                vf.positions.len(),
                vf.image_embeds.rows()
            )));
        }
        if vf.deepstack.len() > self.layers.len() {
            return Err(ModelError::Input("more DeepStack features than text layers".into()));
        }
        let idx: Vec<u32> = vf.positions.iter().map(|&p| p as u32).collect();
        Ok(e.upload_u32("text.image_positions", &idx)?)
    }
}
