//! The World Adapter (the project's definition, world-adapter.md): a Perceiver resampler whose K
//! learned queries cross-attend to the VLM sequence, self-attend, and pass a GELU FFN in each of L
//! pre-norm blocks; the normed result is the world tokens W, the action expert's only context.

use crate::error::{ModelError, Result};
use crate::weights::{LayerNorm, Linear};
use worldtokens_engine::kernels::{self, Activation, Attention, Epilogue, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::AdapterSizes;
use worldtokens_loader::Checkpoint;

struct Mha {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
}

impl Mha {
    fn load(e: &Engine, s: &worldtokens_loader::Scope, d: usize, d_kv: usize, dtype: DType) -> Result<Mha> {
        Ok(Mha {
            q: Linear::load(e, &s.pp("q_proj"), d, &[d], true, dtype)?,
            k: Linear::load(e, &s.pp("k_proj"), d, &[d_kv], true, dtype)?,
            v: Linear::load(e, &s.pp("v_proj"), d, &[d_kv], true, dtype)?,
            o: Linear::load(e, &s.pp("o_proj"), d, &[d], true, dtype)?,
        })
    }
}

struct Block {
    norm_query: LayerNorm,
    norm_context: LayerNorm,
    cross: Mha,
    norm_self: LayerNorm,
    self_attn: Mha,
    norm_ffn: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

pub struct WorldAdapter {
    /// Sizes from `policy_config.json`.
    pub cfg: AdapterSizes,
    /// Width of the VLM features it reads (d_h).
    pub context_size: usize,
    queries: Tensor,
    blocks: Vec<Block>,
    norm_out: LayerNorm,
}

/// The recorded adapter's inputs and output.
pub struct AdapterIo {
    /// (K, d) world tokens.
    pub world_tokens: Tensor,
}

impl WorldAdapter {
    /// Load `world_adapter.*` (matrices in `dtype`, norms, biases and queries in f32).
    /// `context_size` is the width of the VLM features (d_h).
    pub fn load(
        e: &Engine,
        ck: &Checkpoint,
        cfg: &AdapterSizes,
        context_size: usize,
        dtype: DType,
    ) -> Result<WorldAdapter> {
        let (d, dh) = (cfg.hidden_size, context_size);
        if cfg.num_heads == 0 || d % cfg.num_heads != 0 {
            return Err(ModelError::Input(format!(
                "world adapter width {d} is not a multiple of {} heads",
                cfg.num_heads
            )));
        }
        let s = ck.scope("world_adapter");
        let q = s.expect("queries", &[cfg.num_queries, d])?;
        let queries = e.upload(&s.key("queries"), &[cfg.num_queries, d], &q.to_f32()?)?;
        let blocks = (0..cfg.num_layers)
            .map(|j| {
                let b = s.pp(format!("blocks.{j}"));
                Ok(Block {
                    norm_query: LayerNorm::load(e, &b.pp("norm_query"), d)?,
                    norm_context: LayerNorm::load(e, &b.pp("norm_context"), dh)?,
                    cross: Mha::load(e, &b.pp("cross_attn"), d, dh, dtype)?,
                    norm_self: LayerNorm::load(e, &b.pp("norm_self"), d)?,
                    self_attn: Mha::load(e, &b.pp("self_attn"), d, d, dtype)?,
                    norm_ffn: LayerNorm::load(e, &b.pp("norm_ffn"), d)?,
                    fc1: Linear::load(e, &b.pp("ffn.fc1"), cfg.ffn_size, &[d], true, dtype)?,
                    fc2: Linear::load(e, &b.pp("ffn.fc2"), d, &[cfg.ffn_size], true, dtype)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(WorldAdapter {
            cfg: cfg.clone(),
            context_size,
            queries,
            blocks,
            norm_out: LayerNorm::load(e, &s.pp("norm_out"), d)?,
        })
    }

    /// Record the adapter reading `context` (S, d_h); `key_mask` (u32 per context row, 0 = padding)
    /// masks padded prompt tokens out of the cross-attention keys.
    pub fn record(&self, rec: &mut Recorder, context: &Tensor, key_mask: Option<&Tensor>) -> Result<AdapterIo> {
        let e = rec.engine();
        let c = &self.cfg;
        let (k, d, s) = (c.num_queries, c.hidden_size, context.rows());
        if context.cols() != self.context_size {
            return Err(ModelError::Input(format!(
                "the adapter reads {}-wide features but `{}` is {:?}",
                self.context_size,
                context.name(),
                context.shape()
            )));
        }
        let hd = d / c.num_heads;
        let eps = c.norm_eps;
        let q = e.zeros("adapter.queries", &[k, d])?;
        let xn = e.zeros("adapter.normed", &[k, d])?;
        let ctx = e.zeros("adapter.context_normed", &[s, self.context_size])?;
        let (qp, att) = (e.zeros("adapter.q", &[k, d])?, e.zeros("adapter.attention", &[k, d])?);
        let (kc, vc) = (e.zeros("adapter.cross_k", &[s, d])?, e.zeros("adapter.cross_v", &[s, d])?);
        let (ks, vs) = (e.zeros("adapter.self_k", &[k, d])?, e.zeros("adapter.self_v", &[k, d])?);
        let mid = e.zeros("adapter.ffn", &[k, c.ffn_size])?;
        let world_tokens = e.zeros("adapter.world_tokens", &[k, d])?;
        let cross = Attention {
            heads: c.num_heads,
            kv_heads: c.num_heads,
            head_dim: hd,
            scale: 1.0 / (hd as f32).sqrt(),
            mask: Mask { key_mask, ..Default::default() },
        };
        let selfa = Attention { mask: Mask::default(), ..cross };
        let ln = |rec: &mut Recorder, n: &LayerNorm, x: &Tensor, y: &Tensor| {
            kernels::layer_norm(rec, x, Some(&n.weight), Some(&n.bias), eps, y)
        };
        let lin = |rec: &mut Recorder, l: &Linear, x: &Tensor, y: &Tensor, ep: Epilogue| {
            kernels::linear(rec, x, &l.weight, l.bias.as_ref(), y, ep)
        };

        rec.region("adapter");
        kernels::copy(rec, &self.queries, &q)?;
        for b in &self.blocks {
            ln(rec, &b.norm_context, context, &ctx)?;
            ln(rec, &b.norm_query, &q, &xn)?;
            lin(rec, &b.cross.q, &xn, &qp, Epilogue::NONE)?;
            lin(rec, &b.cross.k, &ctx, &kc, Epilogue::NONE)?;
            lin(rec, &b.cross.v, &ctx, &vc, Epilogue::NONE)?;
            kernels::attention(rec, &cross, &qp, &kc, &vc, &att)?;
            lin(rec, &b.cross.o, &att, &q, Epilogue::RESIDUAL)?;
            ln(rec, &b.norm_self, &q, &xn)?;
            lin(rec, &b.self_attn.q, &xn, &qp, Epilogue::NONE)?;
            lin(rec, &b.self_attn.k, &xn, &ks, Epilogue::NONE)?;
            lin(rec, &b.self_attn.v, &xn, &vs, Epilogue::NONE)?;
            kernels::attention(rec, &selfa, &qp, &ks, &vs, &att)?;
            lin(rec, &b.self_attn.o, &att, &q, Epilogue::RESIDUAL)?;
            ln(rec, &b.norm_ffn, &q, &xn)?;
            lin(rec, &b.fc1, &xn, &mid, Epilogue::act(Activation::GeluErf))?;
            lin(rec, &b.fc2, &mid, &q, Epilogue::RESIDUAL)?;
        }
        ln(rec, &self.norm_out, &q, &world_tokens)?;
        Ok(AdapterIo { world_tokens })
    }
}

/// (key, shape) of every `world_adapter.*` tensor for these sizes reading `context_size`-wide
/// VLM features: what loading expects, what synthesis writes, what conversion keeps.
pub fn manifest(cfg: &AdapterSizes, context_size: usize) -> Vec<(String, Vec<usize>)> {
    let (d, dh, f) = (cfg.hidden_size, context_size, cfg.ffn_size);
    let mut m = vec![("world_adapter.queries".to_string(), vec![cfg.num_queries, d])];
    let mut add = |k: String, s: &[usize]| m.push((k, s.to_vec()));
    for j in 0..cfg.num_layers {
        let b = format!("world_adapter.blocks.{j}");
        for (n, w) in [("norm_query", d), ("norm_context", dh), ("norm_self", d), ("norm_ffn", d)] {
            add(format!("{b}.{n}.weight"), &[w]);
            add(format!("{b}.{n}.bias"), &[w]);
        }
        for (attn, kv) in [("cross_attn", dh), ("self_attn", d)] {
            for (p, inp) in [("q_proj", d), ("k_proj", kv), ("v_proj", kv), ("o_proj", d)] {
                add(format!("{b}.{attn}.{p}.weight"), &[d, inp]);
                add(format!("{b}.{attn}.{p}.bias"), &[d]);
            }
        }
        add(format!("{b}.ffn.fc1.weight"), &[f, d]);
        add(format!("{b}.ffn.fc1.bias"), &[f]);
        add(format!("{b}.ffn.fc2.weight"), &[d, f]);
        add(format!("{b}.ffn.fc2.bias"), &[d]);
    }
    add("world_adapter.norm_out.weight".into(), &[d]);
    add("world_adapter.norm_out.bias".into(), &[d]);
    m
}
