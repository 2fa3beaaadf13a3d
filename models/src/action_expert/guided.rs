//! Real-time chunking's flow steps (docs/REFERENCE.md §9.5): each flow step's velocity corrected
//! towards the previous chunk's actions on the prefix rows, with the vector-Jacobian product of
//! the denoiser `D(x) = x + (1 − t)·v(x)` through the whole action expert, on the GPU.
//!
//! One guided flow step records:
//! * the forward pass of [`ActionExpert::velocity`], unfused where the backward pass needs what a
//!   fusion would not keep (each block's residual stream at its two norms, the projected q | k | v,
//!   the activations' inputs) into [`Saved`];
//! * `r = w_k ⊙ (Y − D(x))`, the weighted error of the denoised actions (`w_k` per row, the
//!   prefix schedule times the step's guidance weight λ_k, written by the host per request);
//! * the backward pass from the cotangent `(1 − t)·r` on v to `u = (1 − t)·rᵀ·∂v/∂x`: every
//!   linear layer as the forward GEMM on its transposed weight ([`Transposed`], transposed once
//!   on the GPU when the step is compiled), LayerNorm, activation and attention gradients
//!   (`worldtokens_engine::kernels::*_grad`), the residual stream's gradient accumulated;
//! * `x += dt·(v + r + u)`: `r + u` is λ_k·g with g = rᵀ·∂D/∂x.
//!
//! The encoder tokens, the conditioning and the state token are constants of the flow; their
//! gradients are never formed. One observation per step (batch 1).

use super::guidance::GuidanceIo;
use super::parts::{ActionExpert, Conditioning, Masks, Scratch};
use crate::error::{ModelError, Result};
use crate::layers::{Input, Linear};
use worldtokens_engine::kernels::{self, Activation, AttentionGrads, Epilogue, FiniteFlag, Modulation, Write};
use worldtokens_engine::{Engine, Recorder, Tensor};

/// Each linear layer the backward pass crosses, as a weight-only layer on its transposed matrix.
pub(super) struct Transposed {
    layer1: Linear,
    /// Of `layer2`, the columns that read `layer1`'s output (the others read τ, a constant).
    layer2: Linear,
    layer3: Linear,
    blocks: Vec<TransposedBlock>,
    proj_out_2: Linear,
    decoder_fc1: Linear,
    decoder_fc2: Linear,
}

struct TransposedBlock {
    /// Self-attention: q | k | v (its input gradient sums the three). Cross-attention: q.
    q: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
}

fn transposed(e: &Engine, l: &Linear) -> Result<Linear> {
    let name = format!("{}ᵀ", l.weight.name());
    Ok(Linear { weight: kernels::transposed_weight(e, &name, &l.weight)?, bias: None })
}

impl Transposed {
    pub(super) fn new(e: &Engine, head: &ActionExpert) -> Result<Transposed> {
        let enc = &head.action_encoder;
        let d = head.cfg.hidden_size;
        // Before its columns are sliced (a quantized matrix's cannot be): the refusal that says why.
        kernels::check_transposable(&enc.layer2.weight)?;
        let layer2_x = Linear { weight: enc.layer2.weight.slice_cols(0, d)?, bias: None };
        let blocks = head
            .transformer_blocks
            .iter()
            .map(|b| {
                Ok(TransposedBlock {
                    q: transposed(e, &b.attn1.q)?,
                    o: transposed(e, &b.attn1.o)?,
                    fc1: transposed(e, &b.ff.fc1)?,
                    fc2: transposed(e, &b.ff.fc2)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Transposed {
            layer1: transposed(e, &enc.layer1)?,
            layer2: transposed(e, &layer2_x)?,
            layer3: transposed(e, &enc.layer3)?,
            blocks,
            proj_out_2: transposed(e, &head.proj_out_2)?,
            decoder_fc1: transposed(e, &head.action_decoder.fc1)?,
            decoder_fc2: transposed(e, &head.action_decoder.fc2)?,
        })
    }
}

/// What the forward pass keeps for the backward pass, and the backward pass's own buffers; one
/// set, reused by every flow step (each step's backward pass runs before the next forward).
pub(super) struct Saved {
    /// (H, D) layer2's output before its SiLU.
    pre2: Tensor,
    /// Per block, the residual stream at its first and second norm (T, D).
    seq_in: Vec<Tensor>,
    seq_mid: Vec<Tensor>,
    /// Per block, the projected q | k | v (self-attention) or q (cross-attention).
    qkv: Vec<Tensor>,
    /// Per block, (T, 4D) fc1's output before the GELU.
    ffn_pre: Vec<Tensor>,
    /// (H, mlp) the decoder's first layer before its ReLU.
    decoder_pre: Tensor,
    /// (H, A): D(x), Y − D(x), r and its (1 − t) multiple, u.
    denoised: Tensor,
    error: Tensor,
    r: Tensor,
    cotangent: Tensor,
    u: Tensor,
    /// Gradients: (H, mlp) ×2, (H, out), (H, D) ×3, (T, D) ×3, (T, 3D), (T, 4D) ×2.
    d_decoder: Tensor,
    d_decoder_pre: Tensor,
    d_output: Tensor,
    d_normed_out: Tensor,
    d_hidden: Tensor,
    d_pre2: Tensor,
    d_features: Tensor,
    d_seq: Tensor,
    d_attention: Tensor,
    d_normed: Tensor,
    d_qkv: Tensor,
    d_ffn: Tensor,
    d_ffn_pre: Tensor,
    /// (T, D) zeros: the non-action rows of the residual stream's gradient start from them.
    zeros: Tensor,
    /// (T, 3·heads) the attention gradient's softmax statistics.
    stats: Tensor,
}

impl Saved {
    pub(super) fn new(e: &Engine, head: &ActionExpert, t: usize) -> Result<Saved> {
        let c = &head.cfg;
        let (d, h, a) = (c.hidden_size, c.action_horizon, c.action_dim);
        let z = |name: &str, shape: &[usize]| e.zeros(&format!("guidance.{name}"), shape);
        let per_block = |name: &str, cols: &dyn Fn(bool) -> usize| -> Result<Vec<Tensor>> {
            head.transformer_blocks
                .iter()
                .enumerate()
                .map(|(i, b)| Ok(z(&format!("{name}.{i}"), &[t, cols(b.cross)])?))
                .collect()
        };
        Ok(Saved {
            pre2: z("layer2_pre", &[h, d])?,
            seq_in: per_block("block_input", &|_| d)?,
            seq_mid: per_block("block_middle", &|_| d)?,
            qkv: per_block("qkv", &|cross| if cross { d } else { 3 * d })?,
            ffn_pre: per_block("ffn_pre", &|_| c.ffn_size)?,
            decoder_pre: z("decoder_pre", &[h, c.mlp_hidden_size])?,
            denoised: z("denoised", &[h, a])?,
            error: z("error", &[h, a])?,
            r: z("r", &[h, a])?,
            cotangent: z("cotangent", &[h, a])?,
            u: z("u", &[h, a])?,
            d_decoder: z("d_decoder", &[h, c.mlp_hidden_size])?,
            d_decoder_pre: z("d_decoder_pre", &[h, c.mlp_hidden_size])?,
            d_output: z("d_output", &[h, c.output_dim])?,
            d_normed_out: z("d_normed_out", &[h, d])?,
            d_hidden: z("d_hidden", &[h, d])?,
            d_pre2: z("d_pre2", &[h, d])?,
            d_features: z("d_features", &[h, d])?,
            d_seq: z("d_sequence", &[t, d])?,
            d_attention: z("d_attention", &[t, d])?,
            d_normed: z("d_normed", &[t, d])?,
            d_qkv: z("d_qkv", &[t, 3 * d])?,
            d_ffn: z("d_ffn", &[t, c.ffn_size])?,
            d_ffn_pre: z("d_ffn_pre", &[t, c.ffn_size])?,
            zeros: z("zeros", &[t, d])?,
            stats: z("attention_stats", &[t, 3 * c.num_heads])?,
        })
    }
}

impl ActionExpert {
    /// One guided flow step at flow time `t` (step `k`, conditioning row `row`): the velocity into
    /// `velocity`, its correction, and `s.x += dt·(v + correction)`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn guided_step(
        &self,
        rec: &mut Recorder,
        (cond, row): (&Conditioning, usize),
        masks: &Masks,
        s: &Scratch,
        (saved, tr, io): (&Saved, &Transposed, &GuidanceIo),
        (k, t, dt): (usize, f32, f32),
        velocity: &Tensor,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        if s.rows.is_some() {
            return Err(ModelError::Input("a guided flow runs one observation per step (batch 1)".into()));
        }
        self.saving_velocity(rec, cond, row, masks, s, saved, velocity, flag)?;
        let h = self.cfg.action_horizon;
        // r = w_k ⊙ (Y − (x + (1 − t)·v)); the cotangent on v is (1 − t)·r.
        let g = saved;
        kernels::copy(rec, &s.x, &g.denoised)?;
        kernels::axpy(rec, 1.0 - t, velocity, &g.denoised)?;
        kernels::copy(rec, &io.prefix, &g.error)?;
        kernels::axpy(rec, -1.0, &g.denoised, &g.error)?;
        kernels::mul(rec, &g.error, &io.weights.slice_rows(k * h, h)?, &g.r)?;
        kernels::scale(rec, 1.0 - t, &g.r, &g.cotangent)?;
        self.velocity_vjp(rec, cond, row, masks, s, saved, tr)?;
        let correction = &io.corrections[k];
        kernels::add(rec, &g.r, &g.u, correction)?;
        kernels::axpy(rec, dt, velocity, &s.x)?;
        Ok(kernels::axpy(rec, dt, correction, &s.x)?)
    }

    /// [`ActionExpert::velocity`]'s computation without its Euler update, keeping in `g` what
    /// the backward pass reads.
    #[allow(clippy::too_many_arguments)]
    fn saving_velocity(
        &self,
        rec: &mut Recorder,
        cond: &Conditioning,
        row: usize,
        masks: &Masks,
        s: &Scratch,
        g: &Saved,
        velocity: &Tensor,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let (d, h) = (self.cfg.hidden_size, self.cfg.action_horizon);
        let enc = &self.action_encoder;
        let features = self.step_features(rec, cond, row, s)?;
        enc.layer1.record(rec, &s.x, &features.slice_cols(0, d)?, Epilogue::NONE)?;
        enc.layer2.record(rec, features, &g.pre2, Epilogue::NONE)?;
        kernels::activation(rec, Activation::Silu, &g.pre2, &s.action_hidden)?;
        kernels::copy(rec, &s.template, &s.sequence)?;
        let actions = s.actions(h)?;
        enc.layer3.record(rec, &s.action_hidden, &actions, Epilogue::RESIDUAL)?;
        let seq = &s.sequence;
        for (i, ((b, kv), m)) in self.transformer_blocks.iter().zip(&s.encoder_kv).zip(&cond.mods).enumerate() {
            kernels::copy(rec, seq, &g.seq_in[i])?;
            let (scale, shift) = b.norm1.scale_shift(&m.slice_rows(row, 1)?)?;
            let x = Input::normed(seq, b.norm1.spec(&scale, &shift), flag);
            b.attn1.q.record_input(rec, x, &g.qkv[i], Epilogue::NONE)?;
            let heads = &b.attn1.heads;
            let (q, k, v, mask) = match kv {
                None => {
                    let (q, k, v) = heads.split_qkv(&g.qkv[i])?;
                    (q, k, v, masks.self_attention)
                }
                Some(kv) => {
                    let (k, v) = heads.split_kv(kv)?;
                    (g.qkv[i].clone(), k, v, masks.cross)
                }
            };
            kernels::attention(rec, &heads.spec(mask), &q, &k, &v, &s.attention.out)?;
            b.attn1.o.record(rec, &s.attention.out, seq, Epilogue::RESIDUAL)?;
            kernels::copy(rec, seq, &g.seq_mid[i])?;
            b.ff.fc1.record_input(rec, Input::normed(seq, b.norm3.spec(), flag), &g.ffn_pre[i], Epilogue::NONE)?;
            kernels::activation(rec, b.ff.act, &g.ffn_pre[i], &s.ffn)?;
            b.ff.fc2.record(rec, &s.ffn, seq, Epilogue::RESIDUAL)?;
        }
        let (scale, shift) = self.norm_out.scale_shift(&cond.out_mod.slice_rows(row, 1)?)?;
        let x = Input::normed(&actions, self.norm_out.spec(&scale, &shift), flag);
        self.proj_out_2.record_input(rec, x, &s.output, Epilogue::NONE)?;
        let dec = &self.action_decoder;
        dec.fc1.record(rec, &s.output, &g.decoder_pre, Epilogue::NONE)?;
        kernels::activation(rec, dec.act, &g.decoder_pre, &s.decoder_hidden)?;
        dec.fc2.record(rec, &s.decoder_hidden, velocity, Epilogue::NONE)
    }

    /// From `g.cotangent` on the velocity to `g.u`, its product with ∂v/∂x, through the layers
    /// `saving_velocity` recorded, in reverse.
    #[allow(clippy::too_many_arguments)]
    fn velocity_vjp(
        &self,
        rec: &mut Recorder,
        cond: &Conditioning,
        row: usize,
        masks: &Masks,
        s: &Scratch,
        g: &Saved,
        tr: &Transposed,
    ) -> Result<()> {
        let (d, h) = (self.cfg.hidden_size, self.cfg.action_horizon);
        let dec = &self.action_decoder;
        tr.decoder_fc2.record(rec, &g.cotangent, &g.d_decoder, Epilogue::NONE)?;
        kernels::activation_grad(rec, dec.act, &g.decoder_pre, &g.d_decoder, &g.d_decoder_pre)?;
        tr.decoder_fc1.record(rec, &g.d_decoder_pre, &g.d_output, Epilogue::NONE)?;
        tr.proj_out_2.record(rec, &g.d_output, &g.d_normed_out, Epilogue::NONE)?;
        // The residual stream's gradient: the action rows from the output norm, the others zero.
        kernels::copy(rec, &g.zeros, &g.d_seq)?;
        let actions = s.actions(h)?;
        let d_actions = g.d_seq.slice_rows(s.first_action, h)?;
        let (scale, shift) = self.norm_out.scale_shift(&cond.out_mod.slice_rows(row, 1)?)?;
        let modulation = Some(Modulation { scale: &scale, shift: &shift });
        kernels::layer_norm_grad(
            rec,
            &actions,
            &g.d_normed_out,
            self.norm_out.eps,
            None,
            modulation,
            &d_actions,
            Write::Set,
        )?;
        for (i, ((b, kv), m)) in self.transformer_blocks.iter().zip(&s.encoder_kv).zip(&cond.mods).enumerate().rev() {
            let tb = &tr.blocks[i];
            // FFN: seq += fc2(gelu(fc1(LN(seq_mid)))).
            tb.fc2.record(rec, &g.d_seq, &g.d_ffn, Epilogue::NONE)?;
            kernels::activation_grad(rec, b.ff.act, &g.ffn_pre[i], &g.d_ffn, &g.d_ffn_pre)?;
            tb.fc1.record(rec, &g.d_ffn_pre, &g.d_normed, Epilogue::NONE)?;
            kernels::layer_norm_grad(
                rec,
                &g.seq_mid[i],
                &g.d_normed,
                b.norm3.eps,
                None,
                None,
                &g.d_seq,
                Write::Accumulate,
            )?;
            // Attention: seq += o(attention(q(LN1(seq_in)), …)).
            tb.o.record(rec, &g.d_seq, &g.d_attention, Epilogue::NONE)?;
            let heads = &b.attn1.heads;
            let d_in = match kv {
                None => {
                    let (q, k, v) = heads.split_qkv(&g.qkv[i])?;
                    let (dq, dk, dv) = heads.split_qkv(&g.d_qkv)?;
                    let grads = AttentionGrads { dq: &dq, dkv: Some((&dk, &dv)) };
                    let spec = heads.spec(masks.self_attention);
                    kernels::attention_grad(rec, &spec, &q, &k, &v, &g.d_attention, &g.stats, grads)?;
                    g.d_qkv.clone()
                }
                Some(kv) => {
                    let (k, v) = heads.split_kv(kv)?;
                    let dq = g.d_qkv.slice_cols(0, d)?;
                    let grads = AttentionGrads { dq: &dq, dkv: None };
                    kernels::attention_grad(
                        rec,
                        &heads.spec(masks.cross),
                        &g.qkv[i],
                        &k,
                        &v,
                        &g.d_attention,
                        &g.stats,
                        grads,
                    )?;
                    dq
                }
            };
            tb.q.record(rec, &d_in, &g.d_normed, Epilogue::NONE)?;
            let (scale, shift) = b.norm1.scale_shift(&m.slice_rows(row, 1)?)?;
            let modulation = Some(Modulation { scale: &scale, shift: &shift });
            kernels::layer_norm_grad(
                rec,
                &g.seq_in[i],
                &g.d_normed,
                b.norm1.eps,
                None,
                modulation,
                &g.d_seq,
                Write::Accumulate,
            )?;
        }
        // The action encoder: actions = template + layer3(silu(layer2([layer1(x) | τ]))).
        tr.layer3.record(rec, &d_actions, &g.d_hidden, Epilogue::NONE)?;
        kernels::activation_grad(rec, Activation::Silu, &g.pre2, &g.d_hidden, &g.d_pre2)?;
        tr.layer2.record(rec, &g.d_pre2, &g.d_features, Epilogue::NONE)?;
        tr.layer1.record(rec, &g.d_features, &g.u, Epilogue::NONE)
    }
}
