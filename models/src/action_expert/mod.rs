//! The GR00T-style DiT flow-matching action expert (docs/REFERENCE.md §8–§9) and its Euler loop,
//! compiled for a fixed number of steps with the conditioning cached:
//! * once, at compile: the timestep embedding of every step's bucket, every AdaLN modulation
//!   vector (per step and block, and the output one) and the action encoder's sinusoid features;
//! * once per control step: the state token and the K/V projections of the encoder tokens (the
//!   world tokens W) for every cross-attention block, reused by all flow steps;
//! * per flow step: action encoder, the DiT blocks, output AdaLN, decoder, `x += dt · v`.
//!
//! A batch of B observations runs as B sequences stacked row-wise: every GEMM reads each weight
//! once for all of them; self-attention sees only its own sequence's rows and cross-attention
//! only its own observation's encoder rows (key ranges); the action rows of the B sequences are
//! gathered into one contiguous (B·H) block for the row-wise layers around the blocks.

mod guidance;
mod guided;
mod parts;

pub use guidance::{guidance_weight, prefix_weights, step_weights, GuidanceIo, Schedule};
pub use parts::{manifest, ActionExpert, FlowIo, FlowOptions};
use parts::{Block, Conditioning, Masks, Scratch};

use crate::error::{ModelError, Result};
use crate::layers::{BatchRanges, Input, Keys, Live, Load, Weights};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, Activation, Epilogue, FiniteFlag, Mask, Sinusoid};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::HeadSizes;
use worldtokens_loader::Checkpoint;

impl Block<Live> {
    /// `sequence` through the block, with this step's `modulation` row (scale | shift).
    fn record(
        &self,
        rec: &mut Recorder,
        modulation: &Tensor,
        encoder_kv: Option<&Tensor>,
        masks: &Masks,
        s: &Scratch,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let seq = &s.sequence;
        let (keys, mask) = match encoder_kv {
            // Cross-attention skips padded encoder rows (the baseline reads the right-padded prompt).
            Some(kv) => (Keys::Projected { kv }, masks.cross),
            None => (Keys::SelfAttention, masks.self_attention),
        };
        // Both norms are fused into the GEMMs that read them.
        let (scale, shift) = self.norm1.scale_shift(modulation)?;
        let x = Input::normed(seq, self.norm1.spec(&scale, &shift), flag);
        self.attn1.record(rec, x, keys, mask, &s.attention, seq)?;
        self.ff.record_input(rec, Input::normed(seq, self.norm3.spec(), flag), &s.ffn, seq, Epilogue::RESIDUAL)
    }
}

impl ActionExpert {
    /// Load `action_model.*` (matrices in `dtype`, the rest in f32).
    pub fn load(
        e: &Engine,
        ck: &Arc<Checkpoint>,
        cfg: &HeadSizes,
        encoder_dim: usize,
        dtype: DType,
    ) -> Result<ActionExpert> {
        ActionExpert::new(&Load::new(e, ck, dtype).pp("action_model"), cfg, encoder_dim)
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
        self.timestep_embedder.record(rec, &tp, &t1, &temb, Epilogue::NONE)?;
        let st = e.zeros(&format!("{name}.silu_temb"), &[n, d])?;
        kernels::activation(rec, Activation::Silu, &temb, &st)?;
        let mut mods = Vec::with_capacity(self.transformer_blocks.len());
        for (i, b) in self.transformer_blocks.iter().enumerate() {
            let m = e.zeros(&format!("{name}.modulation.{i}"), &[n, 2 * d])?;
            b.norm1.modulation(rec, &st, &m)?;
            mods.push(m);
        }
        let out_mod = e.zeros(&format!("{name}.output_modulation"), &[n, 2 * d])?;
        self.norm_out.modulation(rec, &st, &out_mod)?;
        let step_rows: Vec<f32> = buckets.iter().flat_map(|&b| std::iter::repeat_n(b, h)).collect();
        let br = e.upload(&format!("{name}.bucket_rows"), &[n * h], &step_rows)?;
        let tau = e.zeros(&format!("{name}.action_time_features"), &[n * h, d])?;
        let sin = Sinusoid { half: d / 2, denom: (d / 2) as f32, base: 10000.0, cos_first: false };
        kernels::sinusoidal(rec, &sin, &br, &tau)?;
        Ok(Conditioning { mods, out_mod, tau })
    }

    fn check(&self, encoder: &Tensor, opts: &FlowOptions) -> Result<()> {
        let c = &self.cfg;
        if opts.steps == 0 {
            return Err(ModelError::Input("the flow needs at least one step".into()));
        }
        if opts.batch == 0 || !encoder.rows().is_multiple_of(opts.batch) {
            return Err(ModelError::Input(format!(
                "a batch of {} observations cannot split {} encoder rows evenly",
                opts.batch,
                encoder.rows()
            )));
        }
        if opts.with_state && self.state_encoder.is_none() {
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
        if c.action_horizon > c.max_seq_len {
            return Err(ModelError::Input(format!(
                "action horizon {} exceeds the position table ({})",
                c.action_horizon, c.max_seq_len
            )));
        }
        Ok(())
    }

    /// Compile the Euler loop reading `encoder` (S_enc, encoder_dim). With cached conditioning the
    /// conditioning graph runs once, now; without, it is recorded into every flow step (the
    /// uncached baseline the benchmark compares against).
    pub fn record(&self, rec: &mut Recorder, encoder: &Tensor, opts: &FlowOptions) -> Result<FlowIo> {
        self.record_checked(rec, encoder, opts, None)
    }

    /// [`Self::record`], raising element `k` of `flags` when a norm of flow step k (every block's,
    /// over the whole sequence, and the output's) reads a non-finite value.
    pub fn record_checked(
        &self,
        rec: &mut Recorder,
        encoder: &Tensor,
        opts: &FlowOptions,
        flags: Option<&Tensor>,
    ) -> Result<FlowIo> {
        self.check(encoder, opts)?;
        let e = rec.engine();
        let c = &self.cfg;
        let (h, a, steps) = (c.action_horizon, c.action_dim, opts.steps);
        let first_action = opts.with_state as usize + c.num_future_tokens;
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
        let bh = opts.batch * h;
        let io = FlowIo {
            noise: e.zeros("flow.noise", &[bh, a])?,
            state: if opts.with_state { Some(e.zeros("flow.state", &[opts.batch, c.state_dim])?) } else { None },
            actions: e.zeros("flow.actions", &[bh, a])?,
            velocities: (0..steps)
                .map(|k| e.zeros(&format!("flow.velocity.{k}"), &[bh, a]))
                .collect::<Result<_, _>>()?,
            guidance: match opts.guidance {
                false => None,
                true => Some(GuidanceIo {
                    prefix: e.zeros("flow.prefix", &[h, a])?,
                    weights: e.zeros("flow.prefix_weights", &[steps * h, a])?,
                    corrections: (0..steps)
                        .map(|k| e.zeros(&format!("flow.correction.{k}"), &[h, a]))
                        .collect::<Result<_, _>>()?,
                }),
            },
        };
        let s = Scratch::new(e, self, first_action, encoder.rows(), opts, cached.is_some())?;
        // The guided flow's saved activations and transposed weights (batch 1).
        let guided = match &io.guidance {
            Some(_) if opts.batch > 1 => {
                return Err(ModelError::Input("the guided flow runs one observation per step (batch 1)".into()))
            }
            Some(_) => Some((guided::Saved::new(e, self, s.t)?, guided::Transposed::new(e, self)?)),
            None => None,
        };
        // What no input changes, written once now: each sequence's future-token rows and its
        // action rows' position embeddings (each flow step starts the sequences from the template
        // and adds the action encoder's output), and with cached conditioning each step's τ_k
        // features.
        let mut pre = e.recorder();
        for b in 0..s.batch {
            let at = b * s.t + first_action;
            let future = s.template.slice_rows(at - c.num_future_tokens, c.num_future_tokens)?;
            kernels::copy(&mut pre, &self.future_tokens, &future)?;
            kernels::copy(&mut pre, &self.position_embedding.slice_rows(0, h)?, &s.template.slice_rows(at, h)?)?;
        }
        if let Some(cond) = &cached {
            for (k, features) in s.action_features.iter().enumerate() {
                self.copy_tau(&mut pre, cond, k, features, s.batch)?;
            }
        }
        pre.finish()?.run()?;
        // Each sequence attends to itself and to its own observation's encoder rows.
        let ranges = BatchRanges::new(opts.batch, s.t, encoder.rows() / opts.batch);
        let masks = Masks {
            self_attention: Mask { ranges: ranges.self_attention.as_deref(), ..Mask::default() },
            cross: Mask { key_mask: opts.encoder_mask, ranges: ranges.cross.as_deref(), ..Mask::default() },
        };

        rec.region("head");
        kernels::copy(rec, &io.noise, &s.x)?;
        self.state_token(rec, &io, &s)?;
        if cached.is_some() {
            self.encoder_kv(rec, encoder, &s)?;
        }
        for (k, velocity) in io.velocities.iter().enumerate() {
            let (cond, row) = match &cached {
                Some(cond) => (cond.clone(), k),
                None => {
                    self.encoder_kv(rec, encoder, &s)?;
                    (self.conditioning(rec, &format!("flow.step{k}"), &buckets[k..k + 1])?, 0)
                }
            };
            let flag = flags.map(|flags| FiniteFlag { flags, slot: k });
            let dt = 1.0 / steps as f32;
            if let (Some((saved, transposed)), Some(gio)) = (&guided, &io.guidance) {
                let t = k as f32 / steps as f32;
                let inputs = (saved, transposed, gio);
                self.guided_step(rec, (&cond, row), &masks, &s, inputs, (k, t, dt), velocity, flag)?;
                continue;
            }
            // The velocity's last GEMM also takes the Euler step x += v / steps.
            let euler = kernels::Euler { target: &s.x, dt };
            self.velocity(rec, &cond, row, &masks, &s, velocity, euler, flag)?;
        }
        kernels::copy(rec, &s.x, &io.actions)?;
        Ok(io)
    }

    /// Step k's τ_k features into the second half of `features`, once per observation.
    fn copy_tau(
        &self,
        rec: &mut Recorder,
        cond: &Conditioning,
        k: usize,
        features: &Tensor,
        batch: usize,
    ) -> Result<()> {
        let (d, h) = (self.cfg.hidden_size, self.cfg.action_horizon);
        for b in 0..batch {
            kernels::copy(rec, &cond.tau.slice_rows(k * h, h)?, &features.slice_rows(b * h, h)?.slice_cols(d, d)?)?;
        }
        Ok(())
    }

    /// The action encoder's (B·H, 2·D) input buffer of a flow step, `[layer1(x) | τ_k]`, its τ_k
    /// half in place: written at compile with cached conditioning, copied now without.
    fn step_features<'s>(
        &self,
        rec: &mut Recorder,
        cond: &Conditioning,
        row: usize,
        s: &'s Scratch,
    ) -> Result<&'s Tensor> {
        if s.tau_written {
            return Ok(&s.action_features[row]);
        }
        let f = &s.action_features[0];
        self.copy_tau(rec, cond, row, f, s.batch)?;
        Ok(f)
    }

    /// Each sequence's state token (when a state is fed), from this control step's states.
    fn state_token(&self, rec: &mut Recorder, io: &FlowIo, s: &Scratch) -> Result<()> {
        if let (Some(state), Some(encoder)) = (&io.state, &self.state_encoder) {
            let e = rec.engine();
            let hidden = e.zeros("flow.state_hidden", &[s.batch, self.cfg.mlp_hidden_size])?;
            match &s.rows {
                None => encoder.record(rec, state, &hidden, &s.template.slice_rows(0, 1)?, Epilogue::NONE)?,
                Some(rows) => {
                    let tokens = e.zeros("flow.state_tokens", &[s.batch, self.cfg.hidden_size])?;
                    encoder.record(rec, state, &hidden, &tokens, Epilogue::NONE)?;
                    kernels::scatter_rows(rec, &tokens, &rows.states, &s.template, false)?;
                }
            }
        }
        Ok(())
    }

    /// K and V of the encoder tokens for every cross-attention block: one GEMM over the stacked
    /// projections where they fit one binding, else one per block.
    fn encoder_kv(&self, rec: &mut Recorder, encoder: &Tensor, s: &Scratch) -> Result<()> {
        if s.encoder_kv_all.cols() == 0 {
            return Ok(());
        }
        if rec.engine().fits_one_binding(&self.encoder_kv.weight) {
            return self.encoder_kv.linear().record(rec, encoder, &s.encoder_kv_all, Epilogue::NONE);
        }
        for (b, kv) in self.transformer_blocks.iter().zip(&s.encoder_kv) {
            if let Some(kv) = kv {
                b.attn1.project_kv(rec, Input::plain(encoder), kv)?;
            }
        }
        Ok(())
    }

    /// One flow step's velocity from the sample `s.x`, conditioning row `row`, and the step's
    /// `euler` update of `s.x` by it.
    #[allow(clippy::too_many_arguments)]
    fn velocity(
        &self,
        rec: &mut Recorder,
        cond: &Conditioning,
        row: usize,
        masks: &Masks,
        s: &Scratch,
        velocity: &Tensor,
        euler: kernels::Euler,
        flag: Option<FiniteFlag>,
    ) -> Result<()> {
        let (d, h) = (self.cfg.hidden_size, self.cfg.action_horizon);
        // Action encoder: [layer1(x), τ_k] → swish(layer2) → layer3, + position rows 0..H.
        let enc = &self.action_encoder;
        let features = self.step_features(rec, cond, row, s)?;
        enc.layer1.record(rec, &s.x, &features.slice_cols(0, d)?, Epilogue::NONE)?;
        enc.layer2.record(rec, features, &s.action_hidden, Epilogue::act(Activation::Silu))?;
        // The sequences restart from the template (state and future tokens, and the position
        // embeddings in the action rows), and the action encoder's output is added into those rows.
        kernels::copy(rec, &s.template, &s.sequence)?;
        let actions = match &s.rows {
            None => {
                let actions = s.actions(h)?;
                enc.layer3.record(rec, &s.action_hidden, &actions, Epilogue::RESIDUAL)?;
                actions
            }
            Some(rows) => {
                enc.layer3.record(rec, &s.action_hidden, &rows.gathered, Epilogue::NONE)?;
                kernels::scatter_rows(rec, &rows.gathered, &rows.actions, &s.sequence, true)?;
                rows.gathered.clone()
            }
        };
        for ((b, kv), m) in self.transformer_blocks.iter().zip(&s.encoder_kv).zip(&cond.mods) {
            b.record(rec, &m.slice_rows(row, 1)?, kv.as_ref(), masks, s, flag)?;
        }
        // Output AdaLN, projection and decoder, on the action rows only: the velocity is the last
        // H rows of each sequence and everything after the blocks is row-wise.
        if let Some(rows) = &s.rows {
            kernels::gather_rows(rec, &s.sequence, &rows.actions, &rows.gathered)?;
        }
        let (scale, shift) = self.norm_out.scale_shift(&cond.out_mod.slice_rows(row, 1)?)?;
        let x = Input::normed(&actions, self.norm_out.spec(&scale, &shift), flag);
        self.proj_out_2.record_input(rec, x, &s.output, Epilogue::NONE)?;
        let dec = &self.action_decoder;
        dec.fc1.record(rec, &s.output, &s.decoder_hidden, Epilogue::act(dec.act))?;
        dec.fc2.record_euler(rec, &s.decoder_hidden, velocity, euler)
    }
}
