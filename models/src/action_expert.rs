//! The GR00T-style DiT flow-matching action expert (policy-reference.md §5B–§6) and its Euler loop,
//! compiled for a fixed number of steps with the conditioning cached:
//! * once, at compile: the timestep embedding of every step's bucket, every AdaLN modulation
//!   vector (per step and block, and the output one) and the action encoder's sinusoid features;
//! * once per control step: the state token and the K/V projections of the encoder tokens (the
//!   world tokens W) for every cross-attention block, reused by all flow steps;
//! * per flow step: action encoder, the DiT blocks, output AdaLN, decoder, `x += dt · v`.

use crate::error::{ModelError, Result};
use crate::weights::Linear;
use worldtokens_engine::kernels::{self, Activation, Attention, Epilogue, Mask, Sinusoid};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::HeadSizes;
use worldtokens_loader::Checkpoint;

struct Block {
    modulation: Linear,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ff1: Linear,
    ff2: Linear,
    cross: bool,
}

pub struct ActionExpert {
    /// Sizes from `policy_config.json`; even blocks cross-attend and odd ones self-attend unless
    /// `interleave_self_attention` is false (the legacy all-cross DiT).
    pub cfg: HeadSizes,
    /// Width of the encoder tokens (the world tokens, or the VLM features for the baseline).
    pub encoder_dim: usize,
    t_lin1: Linear,
    t_lin2: Linear,
    blocks: Vec<Block>,
    proj_out_1: Linear,
    proj_out_2: Linear,
    a1: Linear,
    a2: Linear,
    a3: Linear,
    state: Option<(Linear, Linear)>,
    d1: Linear,
    d2: Linear,
    future: Tensor,
    position: Tensor,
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
}

#[derive(Clone)]
struct Conditioning {
    /// Per block (rows = buckets, 2·D): scale | shift.
    mods: Vec<Tensor>,
    /// (rows, 2·D): shift | scale.
    out_mod: Tensor,
    /// (rows·H, D): the action encoder's sinusoid features.
    tau: Tensor,
}

/// The compiled control step's inputs and outputs.
pub struct FlowIo {
    /// (H, A) initial noise, written before each run.
    pub noise: Tensor,
    /// (1, state_dim) when the policy uses a state.
    pub state: Option<Tensor>,
    /// (H, A) normalized actions after the last step.
    pub actions: Tensor,
    /// (H, A) velocity of each flow step.
    pub velocities: Vec<Tensor>,
}

impl ActionExpert {
    /// Load `action_model.*`; which blocks cross-attend follows the config and is checked against
    /// the `to_k` shapes where they tell the variants apart.
    pub fn load(
        e: &Engine,
        ck: &Checkpoint,
        cfg: &HeadSizes,
        encoder_dim: usize,
        dtype: DType,
    ) -> Result<ActionExpert> {
        let (d, enc) = (cfg.hidden_size, encoder_dim);
        if cfg.ffn_size != 4 * d {
            return Err(ModelError::Input(format!("the DiT FFN is 4 × its width ({}), not {}", 4 * d, cfg.ffn_size)));
        }
        if cfg.num_heads == 0 || d % cfg.num_heads != 0 {
            return Err(ModelError::Input(format!("DiT width {d} is not a multiple of {} heads", cfg.num_heads)));
        }
        let s = ck.scope("action_model");
        let m = s.pp("model");
        let lin = |sc: worldtokens_loader::Scope, o: usize, i: usize| Linear::load(e, &sc, o, &[i], true, dtype);
        let t = m.pp("timestep_encoder.timestep_embedder");
        let blocks = (0..cfg.num_layers)
            .map(|i| {
                let b = m.pp(format!("transformer_blocks.{i}"));
                let cross = !cfg.interleave_self_attention || i % 2 == 0;
                let kv_in = if cross { enc } else { d };
                if let Some(k) = ck.get(&b.key("attn1.to_k.weight")) {
                    if k.shape != [d, kv_in] {
                        return Err(ModelError::Input(format!(
                            "transformer_blocks.{i}.attn1.to_k is {:?} but a {} block needs ({d}, {kv_in}); \
                             set interleave_self_attention to match the checkpoint",
                            k.shape,
                            if cross { "cross-attention" } else { "self-attention" }
                        )));
                    }
                }
                Ok(Block {
                    modulation: lin(b.pp("norm1.linear"), 2 * d, d)?,
                    q: lin(b.pp("attn1.to_q"), d, d)?,
                    k: lin(b.pp("attn1.to_k"), d, kv_in)?,
                    v: lin(b.pp("attn1.to_v"), d, kv_in)?,
                    out: lin(b.pp("attn1.to_out.0"), d, d)?,
                    ff1: lin(b.pp("ff.net.0.proj"), 4 * d, d)?,
                    ff2: lin(b.pp("ff.net.2"), d, 4 * d)?,
                    cross,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let table = |name: &str, rows: usize| -> Result<Tensor> {
            let t = s.expect(name, &[rows, d])?;
            Ok(e.upload(&s.key(name), &[rows, d], &t.to_f32()?)?)
        };
        let state = if cfg.state_dim > 0 {
            Some((
                lin(s.pp("state_encoder.layer1"), cfg.mlp_hidden_size, cfg.state_dim)?,
                lin(s.pp("state_encoder.layer2"), d, cfg.mlp_hidden_size)?,
            ))
        } else {
            None
        };
        Ok(ActionExpert {
            cfg: cfg.clone(),
            encoder_dim,
            t_lin1: lin(t.pp("linear_1"), d, 256)?,
            t_lin2: lin(t.pp("linear_2"), d, d)?,
            blocks,
            proj_out_1: lin(m.pp("proj_out_1"), 2 * d, d)?,
            proj_out_2: lin(m.pp("proj_out_2"), cfg.output_dim, d)?,
            a1: lin(s.pp("action_encoder.layer1"), d, cfg.action_dim)?,
            a2: lin(s.pp("action_encoder.layer2"), d, 2 * d)?,
            a3: lin(s.pp("action_encoder.layer3"), d, d)?,
            state,
            d1: lin(s.pp("action_decoder.layer1"), cfg.mlp_hidden_size, cfg.output_dim)?,
            d2: lin(s.pp("action_decoder.layer2"), cfg.action_dim, cfg.mlp_hidden_size)?,
            future: table("future_tokens.weight", cfg.num_future_tokens)?,
            position: table("position_embedding.weight", cfg.max_seq_len)?,
        })
    }

    /// Record the conditioning for these buckets into `rec`: per bucket temb → silu → every
    /// block's modulation vector and the output one, and the action encoder's sinusoid rows.
    fn conditioning(&self, rec: &mut Recorder, name: &str, buckets: &[f32]) -> Result<Conditioning> {
        let e = rec.engine();
        let (d, h, n) = (self.cfg.hidden_size, self.cfg.action_horizon, buckets.len());
        let bt = e.upload(&format!("{name}.buckets"), &[n], buckets)?;
        let tp = e.zeros(&format!("{name}.timestep_features"), &[n, 256])?;
        kernels::sinusoidal(rec, &Sinusoid { half: 128, denom: 127.0, base: 10000.0, cos_first: true }, &bt, &tp)?;
        let t1 = e.zeros(&format!("{name}.temb_hidden"), &[n, d])?;
        let temb = e.zeros(&format!("{name}.temb"), &[n, d])?;
        let l1 = &self.t_lin1;
        kernels::linear(rec, &tp, &l1.weight, l1.bias.as_ref(), &t1, Epilogue::act(Activation::Silu))?;
        kernels::linear(rec, &t1, &self.t_lin2.weight, self.t_lin2.bias.as_ref(), &temb, Epilogue::NONE)?;
        let st = e.zeros(&format!("{name}.silu_temb"), &[n, d])?;
        kernels::activation(rec, Activation::Silu, &temb, &st)?;
        let mods: Vec<Tensor> = self
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let m = e.zeros(&format!("{name}.modulation.{i}"), &[n, 2 * d])?;
                kernels::linear(rec, &st, &b.modulation.weight, b.modulation.bias.as_ref(), &m, Epilogue::NONE)?;
                Ok(m)
            })
            .collect::<Result<_>>()?;
        let out_mod = e.zeros(&format!("{name}.output_modulation"), &[n, 2 * d])?;
        let p1 = &self.proj_out_1;
        kernels::linear(rec, &st, &p1.weight, p1.bias.as_ref(), &out_mod, Epilogue::NONE)?;
        let step_rows: Vec<f32> = buckets.iter().flat_map(|&b| std::iter::repeat_n(b, h)).collect();
        let br = e.upload(&format!("{name}.bucket_rows"), &[n * h], &step_rows)?;
        let tau = e.zeros(&format!("{name}.action_time_features"), &[n * h, d])?;
        let sin = Sinusoid { half: d / 2, denom: (d / 2) as f32, base: 10000.0, cos_first: false };
        kernels::sinusoidal(rec, &sin, &br, &tau)?;
        Ok(Conditioning { mods, out_mod, tau })
    }

    /// Compile the Euler loop reading `encoder` (S_enc, encoder_dim). With cached conditioning the
    /// conditioning graph runs once, now; without, it is recorded into every flow step (the
    /// uncached baseline the benchmark compares against).
    pub fn record(&self, rec: &mut Recorder, encoder: &Tensor, opts: &FlowOptions) -> Result<FlowIo> {
        let e = rec.engine();
        let c = &self.cfg;
        let (d, h, a, steps, with_state) = (c.hidden_size, c.action_horizon, c.action_dim, opts.steps, opts.with_state);
        if steps == 0 {
            return Err(ModelError::Input("the flow needs at least one step".into()));
        }
        if with_state && self.state.is_none() {
            return Err(ModelError::Input(
                "a state was given but the policy has no state encoder (state_dim = 0)".into(),
            ));
        }
        if encoder.cols() != self.encoder_dim {
            return Err(ModelError::Input(format!(
                "the action expert reads {}-wide encoder tokens, got {:?}",
                self.encoder_dim,
                encoder.shape()
            )));
        }
        if h > c.max_seq_len {
            return Err(ModelError::Input(format!(
                "action horizon {h} exceeds the position table ({})",
                c.max_seq_len
            )));
        }
        let s0 = with_state as usize;
        let t_len = s0 + c.num_future_tokens + h;
        let first_action = s0 + c.num_future_tokens;
        let buckets: Vec<f32> =
            (0..steps).map(|k| ((k as f64 / steps as f64) * c.num_timestep_buckets as f64) as u32 as f32).collect();
        let cached = if opts.cache_conditioning {
            let mut pre = e.recorder();
            let cond = self.conditioning(&mut pre, "flow.cached", &buckets)?;
            pre.finish()?.run()?;
            Some(cond)
        } else {
            None
        };

        // Per control step: inputs, the state token, the template rows and the encoder K/V.
        let noise = e.zeros("flow.noise", &[h, a])?;
        let x = e.zeros("flow.x", &[h, a])?;
        let state = if with_state { Some(e.zeros("flow.state", &[1, c.state_dim])?) } else { None };
        let template = e.zeros("flow.template", &[t_len, d])?;
        let seq = e.zeros("flow.sequence", &[t_len, d])?;
        let n = e.zeros("flow.normed", &[t_len, d])?;
        let q = e.zeros("flow.q", &[t_len, d])?;
        let (ks, vs) = (e.zeros("flow.k", &[t_len, d])?, e.zeros("flow.v", &[t_len, d])?);
        let att = e.zeros("flow.attention", &[t_len, d])?;
        let ff = e.zeros("flow.ffn", &[t_len, 4 * d])?;
        let cat = e.zeros("flow.action_features", &[h, 2 * d])?;
        let ah = e.zeros("flow.action_hidden", &[h, d])?;
        let yo = e.zeros("flow.output_normed", &[h, d])?;
        let y = e.zeros("flow.output", &[h, c.output_dim])?;
        let dh = e.zeros("flow.decoder_hidden", &[h, c.mlp_hidden_size])?;
        let actions = e.zeros("flow.actions", &[h, a])?;
        let velocities: Vec<Tensor> =
            (0..steps).map(|k| e.zeros(&format!("flow.velocity.{k}"), &[h, a])).collect::<Result<_, _>>()?;
        let s_enc = encoder.rows();
        let enc_kv: Vec<Option<(Tensor, Tensor)>> = self
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| {
                if !b.cross {
                    return Ok(None);
                }
                Ok(Some((
                    e.zeros(&format!("flow.encoder_k.{i}"), &[s_enc, d])?,
                    e.zeros(&format!("flow.encoder_v.{i}"), &[s_enc, d])?,
                )))
            })
            .collect::<Result<_>>()?;
        let hd = d / c.num_heads;
        let spec = Attention {
            heads: c.num_heads,
            kv_heads: c.num_heads,
            head_dim: hd,
            scale: 1.0 / (hd as f32).sqrt(),
            mask: Mask::default(),
        };
        // Cross-attention skips padded encoder rows (the baseline reads the right-padded prompt).
        let cross_spec = Attention { mask: Mask { key_mask: opts.encoder_mask, ..Mask::default() }, ..spec };
        let lin = |rec: &mut Recorder, l: &Linear, x: &Tensor, y: &Tensor, ep: Epilogue| {
            kernels::linear(rec, x, &l.weight, l.bias.as_ref(), y, ep)
        };

        rec.region("head");
        kernels::copy(rec, &noise, &x)?;
        if let (Some(st_in), Some((l1, l2))) = (&state, &self.state) {
            let sh = e.zeros("flow.state_hidden", &[1, c.mlp_hidden_size])?;
            lin(rec, l1, st_in, &sh, Epilogue::act(Activation::Relu))?;
            lin(rec, l2, &sh, &template.slice_rows(0, 1)?, Epilogue::NONE)?;
        }
        kernels::copy(rec, &self.future, &template.slice_rows(s0, c.num_future_tokens)?)?;
        let encoder_kv = |rec: &mut Recorder| -> Result<()> {
            for (b, kv) in self.blocks.iter().zip(&enc_kv) {
                if let Some((k, v)) = kv {
                    lin(rec, &b.k, encoder, k, Epilogue::NONE)?;
                    lin(rec, &b.v, encoder, v, Epilogue::NONE)?;
                }
            }
            Ok(())
        };
        if cached.is_some() {
            encoder_kv(rec)?;
        }
        let actions_rows = seq.slice_rows(first_action, h)?;
        let dt = 1.0 / steps as f32;
        for k in 0..steps {
            let (cond, row) = match &cached {
                Some(cond) => (cond.clone(), k),
                None => {
                    encoder_kv(rec)?;
                    (self.conditioning(rec, &format!("flow.step{k}"), &buckets[k..k + 1])?, 0)
                }
            };
            // Action encoder: [layer1(x), τ_k] → swish(layer2) → layer3, + position rows 0..H.
            lin(rec, &self.a1, &x, &cat.slice_cols(0, d)?, Epilogue::NONE)?;
            kernels::copy(rec, &cond.tau.slice_rows(row * h, h)?, &cat.slice_cols(d, d)?)?;
            lin(rec, &self.a2, &cat, &ah, Epilogue::act(Activation::Silu))?;
            if first_action > 0 {
                kernels::copy(rec, &template.slice_rows(0, first_action)?, &seq.slice_rows(0, first_action)?)?;
            }
            lin(rec, &self.a3, &ah, &actions_rows, Epilogue::NONE)?;
            kernels::axpy(rec, 1.0, &self.position.slice_rows(0, h)?, &actions_rows)?;
            for (i, (b, kv)) in self.blocks.iter().zip(&enc_kv).enumerate() {
                let m = cond.mods[i].slice_rows(row, 1)?;
                let (scale, shift) = (m.slice_cols(0, d)?, m.slice_cols(d, d)?);
                kernels::adaln(rec, &seq, &scale, &shift, 1e-5, &n)?;
                lin(rec, &b.q, &n, &q, Epilogue::NONE)?;
                match kv {
                    Some((ke, ve)) => kernels::attention(rec, &cross_spec, &q, ke, ve, &att)?,
                    None => {
                        lin(rec, &b.k, &n, &ks, Epilogue::NONE)?;
                        lin(rec, &b.v, &n, &vs, Epilogue::NONE)?;
                        kernels::attention(rec, &spec, &q, &ks, &vs, &att)?;
                    }
                }
                lin(rec, &b.out, &att, &seq, Epilogue::RESIDUAL)?;
                kernels::layer_norm(rec, &seq, None, None, 1e-5, &n)?;
                lin(rec, &b.ff1, &n, &ff, Epilogue::act(Activation::GeluTanh))?;
                lin(rec, &b.ff2, &ff, &seq, Epilogue::RESIDUAL)?;
            }
            // Output AdaLN (shift first), projection and decoder, on the action rows only: the
            // velocity is the last H rows and everything after the blocks is row-wise.
            let om = cond.out_mod.slice_rows(row, 1)?;
            let (shift, scale) = (om.slice_cols(0, d)?, om.slice_cols(d, d)?);
            kernels::adaln(rec, &actions_rows, &scale, &shift, 1e-6, &yo)?;
            lin(rec, &self.proj_out_2, &yo, &y, Epilogue::NONE)?;
            lin(rec, &self.d1, &y, &dh, Epilogue::act(Activation::Relu))?;
            lin(rec, &self.d2, &dh, &velocities[k], Epilogue::NONE)?;
            kernels::euler_step(rec, dt, &velocities[k], &x)?;
        }
        kernels::copy(rec, &x, &actions)?;
        Ok(FlowIo { noise, state, actions, velocities })
    }
}

/// (key, shape) of every `action_model.*` tensor for these sizes reading `encoder_dim`-wide
/// encoder tokens (policy-reference.md §5B.2); the state encoder only when `state_dim > 0`.
pub fn manifest(cfg: &HeadSizes, encoder_dim: usize) -> Vec<(String, Vec<usize>)> {
    let (d, mlp) = (cfg.hidden_size, cfg.mlp_hidden_size);
    let mut m: Vec<(String, Vec<usize>)> = Vec::new();
    let mut lin = |k: &str, o: usize, i: usize| {
        m.push((format!("action_model.{k}.weight"), vec![o, i]));
        m.push((format!("action_model.{k}.bias"), vec![o]));
    };
    lin("model.timestep_encoder.timestep_embedder.linear_1", d, 256);
    lin("model.timestep_encoder.timestep_embedder.linear_2", d, d);
    for i in 0..cfg.num_layers {
        let b = format!("model.transformer_blocks.{i}");
        let kv = if !cfg.interleave_self_attention || i % 2 == 0 { encoder_dim } else { d };
        lin(&format!("{b}.norm1.linear"), 2 * d, d);
        lin(&format!("{b}.attn1.to_q"), d, d);
        lin(&format!("{b}.attn1.to_k"), d, kv);
        lin(&format!("{b}.attn1.to_v"), d, kv);
        lin(&format!("{b}.attn1.to_out.0"), d, d);
        lin(&format!("{b}.ff.net.0.proj"), cfg.ffn_size, d);
        lin(&format!("{b}.ff.net.2"), d, cfg.ffn_size);
    }
    lin("model.proj_out_1", 2 * d, d);
    lin("model.proj_out_2", cfg.output_dim, d);
    lin("action_encoder.layer1", d, cfg.action_dim);
    lin("action_encoder.layer2", d, 2 * d);
    lin("action_encoder.layer3", d, d);
    if cfg.state_dim > 0 {
        lin("state_encoder.layer1", mlp, cfg.state_dim);
        lin("state_encoder.layer2", d, mlp);
    }
    lin("action_decoder.layer1", mlp, cfg.output_dim);
    lin("action_decoder.layer2", cfg.action_dim, mlp);
    m.push(("action_model.future_tokens.weight".into(), vec![cfg.num_future_tokens, d]));
    m.push(("action_model.position_embedding.weight".into(), vec![cfg.max_seq_len, d]));
    m
}
