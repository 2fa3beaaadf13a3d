//! The Qwen3-VL language model over all prompt tokens in one prefill (policy-reference.md §3):
//! RMSNorm, q_norm / k_norm, grouped-query causal attention with interleaved MRoPE, SwiGLU, and
//! DeepStack injection into the image positions after the first layers.
//!
//! The token-embedding table stays on the host: its rows are gathered from the memory-mapped
//! checkpoint for each prompt (`embed`), so the 151936-row table never needs a GPU binding.

use crate::error::{ModelError, Result};
use crate::weights::{vector, Linear};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, Attention, Epilogue, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::{Checkpoint, TextConfig};

struct Layer {
    input_norm: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    q_norm: Tensor,
    k_norm: Tensor,
    post_norm: Tensor,
    gate: Linear,
    up: Linear,
    down: Linear,
}

pub struct Text {
    pub cfg: TextConfig,
    ckpt: Arc<Checkpoint>,
    layers: Vec<Layer>,
    norm: Tensor,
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

/// What the vision tower feeds the language model.
pub struct VisionFeatures<'a> {
    pub image_embeds: &'a Tensor,
    pub deepstack: &'a [Tensor],
    /// Prompt positions of the image tokens, in order (one per image-embedding row).
    pub positions: &'a [usize],
}

impl Text {
    /// Load `model.language_model.*` (matrices in `dtype`, norms in f32); the embedding table stays
    /// in the mapped checkpoint.
    pub fn load(e: &Engine, ckpt: Arc<Checkpoint>, cfg: &TextConfig, dtype: DType) -> Result<Text> {
        let s = ckpt.scope("model.language_model");
        let (d, hd) = (cfg.hidden_size, cfg.head_dim);
        let (qd, kvd, f) = (cfg.num_attention_heads * hd, cfg.num_key_value_heads * hd, cfg.intermediate_size);
        s.expect("embed_tokens.weight", &[cfg.vocab_size, d])?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|l| {
                let b = s.pp(format!("layers.{l}"));
                let a = b.pp("self_attn");
                let m = b.pp("mlp");
                Ok(Layer {
                    input_norm: vector(e, &b.pp("input_layernorm"), "weight", d)?,
                    q: Linear::load(e, &a.pp("q_proj"), qd, &[d], false, dtype)?,
                    k: Linear::load(e, &a.pp("k_proj"), kvd, &[d], false, dtype)?,
                    v: Linear::load(e, &a.pp("v_proj"), kvd, &[d], false, dtype)?,
                    o: Linear::load(e, &a.pp("o_proj"), d, &[qd], false, dtype)?,
                    q_norm: vector(e, &a.pp("q_norm"), "weight", hd)?,
                    k_norm: vector(e, &a.pp("k_norm"), "weight", hd)?,
                    post_norm: vector(e, &b.pp("post_attention_layernorm"), "weight", d)?,
                    gate: Linear::load(e, &m.pp("gate_proj"), f, &[d], false, dtype)?,
                    up: Linear::load(e, &m.pp("up_proj"), f, &[d], false, dtype)?,
                    down: Linear::load(e, &m.pp("down_proj"), d, &[f], false, dtype)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = vector(e, &s.pp("norm"), "weight", d)?;
        Ok(Text { cfg: cfg.clone(), ckpt, layers, norm })
    }

    /// Input embeddings of `ids` (S × d, f32), gathered on the host from the mapped table.
    pub fn embed(&self, ids: &[u32]) -> Result<Vec<f32>> {
        let d = self.cfg.hidden_size;
        let t = self.ckpt.expect("model.language_model.embed_tokens.weight", &[self.cfg.vocab_size, d])?;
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
        let c = &self.cfg;
        let (s, d, hd) = (seq_len, c.hidden_size, c.head_dim);
        let (heads, kv) = (c.num_attention_heads, c.num_key_value_heads);
        let eps = c.rms_norm_eps as f32;
        let embeds = e.zeros("text.embeds", &[s, d])?;
        let rope_cos = e.zeros("text.rope.cos", &[s, hd / 2])?;
        let rope_sin = e.zeros("text.rope.sin", &[s, hd / 2])?;
        let x = e.zeros("text.hidden", &[s, d])?;
        let h = e.zeros("text.normed", &[s, d])?;
        let q = e.zeros("text.q", &[s, heads * hd])?;
        let k = e.zeros("text.k", &[s, kv * hd])?;
        let v = e.zeros("text.v", &[s, kv * hd])?;
        let qn = e.zeros("text.q_normed", &[s, heads * hd])?;
        let kn = e.zeros("text.k_normed", &[s, kv * hd])?;
        let att = e.zeros("text.attention", &[s, heads * hd])?;
        let gate = e.zeros("text.gate", &[s, c.intermediate_size])?;
        let up = e.zeros("text.up", &[s, c.intermediate_size])?;
        let mlp = e.zeros("text.mlp", &[s, c.intermediate_size])?;
        let hidden_normed = e.zeros("text.hidden_normed", &[s, d])?;
        let slots = match &vision {
            Some(vf) => {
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
                Some(e.upload_u32("text.image_positions", &idx)?)
            }
            None => None,
        };
        let spec = Attention {
            heads,
            kv_heads: kv,
            head_dim: hd,
            scale: 1.0 / (hd as f32).sqrt(),
            mask: Mask { causal: Some(0), ..Default::default() },
        };
        let mut layers = Vec::new();
        let mut capture = |rec: &mut Recorder, name: String| -> Result<()> {
            if capture_layers {
                let t = e.zeros(&name, &[s, d])?;
                kernels::copy(rec, &x, &t)?;
                layers.push(t);
            }
            Ok(())
        };

        rec.region("text");
        kernels::copy(rec, &embeds, &x)?;
        if let (Some(vf), Some(slots)) = (&vision, &slots) {
            kernels::scatter_rows(rec, vf.image_embeds, slots, &x, false)?;
        }
        capture(rec, "text.hidden.0".into())?;
        for (l, ly) in self.layers.iter().enumerate().take(layers_run) {
            kernels::rms_norm(rec, &x, Some(&ly.input_norm), eps, &h)?;
            kernels::linear(rec, &h, &ly.q.weight, None, &q, Epilogue::NONE)?;
            kernels::linear(rec, &h, &ly.k.weight, None, &k, Epilogue::NONE)?;
            kernels::linear(rec, &h, &ly.v.weight, None, &v, Epilogue::NONE)?;
            kernels::rms_norm(
                rec,
                &q.reshape(&[s * heads, hd])?,
                Some(&ly.q_norm),
                eps,
                &qn.reshape(&[s * heads, hd])?,
            )?;
            kernels::rms_norm(rec, &k.reshape(&[s * kv, hd])?, Some(&ly.k_norm), eps, &kn.reshape(&[s * kv, hd])?)?;
            kernels::rope(rec, &qn, heads, hd, &rope_cos, &rope_sin)?;
            kernels::rope(rec, &kn, kv, hd, &rope_cos, &rope_sin)?;
            kernels::attention(rec, &spec, &qn, &kn, &v, &att)?;
            kernels::linear(rec, &att, &ly.o.weight, None, &x, Epilogue::RESIDUAL)?;
            kernels::rms_norm(rec, &x, Some(&ly.post_norm), eps, &h)?;
            kernels::linear(rec, &h, &ly.gate.weight, None, &gate, Epilogue::NONE)?;
            kernels::linear(rec, &h, &ly.up.weight, None, &up, Epilogue::NONE)?;
            kernels::swiglu(rec, &gate, &up, &mlp)?;
            kernels::linear(rec, &mlp, &ly.down.weight, None, &x, Epilogue::RESIDUAL)?;
            if let (Some(vf), Some(slots)) = (&vision, &slots) {
                if let Some(ds) = vf.deepstack.get(l) {
                    kernels::scatter_rows(rec, ds, slots, &x, true)?;
                }
            }
            capture(rec, format!("text.hidden.{}", l + 1))?;
        }
        kernels::rms_norm(rec, &x, Some(&self.norm), eps, &hidden_normed)?;
        Ok(TextIo { embeds, rope_cos, rope_sin, hidden_prenorm: x, hidden_normed, layers })
    }
}
