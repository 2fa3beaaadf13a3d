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

pub use guidance::{guidance_weight, prefix_weights, step_weights, GuidanceIo, Schedule};

use crate::error::{ModelError, Result};
use crate::layers::{
    AdaLayerNorm, AttentionScratch, BatchRanges, Heads, Input, Keys, LayerNorm, Linear, Live, Load, Manifest, Mlp,
    Mode, ModulationOrder, MultiHeadAttention, Stack, WeightSpec, Weights,
};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, Activation, Epilogue, FiniteFlag, Mask, Sinusoid};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::policy::HeadSizes;
use worldtokens_loader::Checkpoint;

/// One DiT block: AdaLN → attention (cross to the encoder tokens, or self) → plain LN → FFN.
struct Block<M: Mode> {
    norm1: AdaLayerNorm<M>,
    attn1: MultiHeadAttention<M>,
    /// `norm3`, affine-free: the FFN's norm is not modulated.
    norm3: LayerNorm<M>,
    ff: Mlp<M>,
    cross: bool,
}

impl<M: Mode> Block<M> {
    /// Block `index`; a cross-attention block's K/V projection goes into `encoder_kv` (the
    /// stack every cross-attention block shares) from row `kv_row` on.
    fn new(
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
struct ActionEncoder<M: Mode> {
    layer1: Linear<M>,
    layer2: Linear<M>,
    layer3: Linear<M>,
}

pub struct ActionExpert<M: Mode = Live> {
    /// Sizes from `policy_config.json`; even blocks cross-attend and odd ones self-attend unless
    /// `interleave_self_attention` is false (the legacy all-cross DiT).
    pub cfg: HeadSizes,
    /// Width of the encoder tokens (the world tokens, or the VLM features for the baseline).
    pub encoder_dim: usize,
    timestep_embedder: Mlp<M>,
    transformer_blocks: Vec<Block<M>>,
    /// Every cross-attention block's K | V projection, stacked (block order).
    encoder_kv: Stack<M>,
    /// `norm_out` modulated by `proj_out_1` (shift first).
    norm_out: AdaLayerNorm<M>,
    proj_out_2: Linear<M>,
    action_encoder: ActionEncoder<M>,
    state_encoder: Option<Mlp<M>>,
    action_decoder: Mlp<M>,
    future_tokens: M::Gpu,
    position_embedding: M::Gpu,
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
struct Conditioning {
    /// Per block (rows = buckets, 2·D): scale | shift.
    mods: Vec<Tensor>,
    /// (rows, 2·D): shift | scale.
    out_mod: Tensor,
    /// (rows·H, D): the action encoder's sinusoid features.
    tau: Tensor,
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
struct Scratch {
    /// (B·H, A) the integrated sample.
    x: Tensor,
    /// (B·T, D) per sequence: state token | future tokens | position rows, written once per
    /// control step.
    template: Tensor,
    /// (B·T, D) the DiT's residual stream: per sequence the template rows, then the action rows.
    sequence: Tensor,
    attention: AttentionScratch,
    ffn: Tensor,
    /// (H, 2·D) [layer1(x) | τ_k] per flow step: with cached conditioning τ_k is written once at
    /// compile, so each step only writes layer1's half; without, one buffer, τ_k copied each step.
    action_features: Vec<Tensor>,
    /// Whether `action_features` hold their τ_k already (cached conditioning).
    tau_written: bool,
    action_hidden: Tensor,
    output: Tensor,
    decoder_hidden: Tensor,
    /// (encoder rows, crosses·2D): every cross-attention block's K | V of the encoder tokens.
    encoder_kv_all: Tensor,
    /// Per block, its columns of `encoder_kv_all` (cross-attention blocks only).
    encoder_kv: Vec<Option<Tensor>>,
    /// Rows of each sequence before its action rows.
    first_action: usize,
    /// Observations (B) and rows per sequence (T).
    batch: usize,
    t: usize,
    /// With B > 1: the B·H action rows' indices in `sequence` (u32), the state rows' (u32), and
    /// a (B·H, D) buffer the action rows are gathered into and scattered from.
    rows: Option<BatchRows>,
}

/// Where a batch's action and state rows sit in its stacked sequences.
struct BatchRows {
    actions: Tensor,
    states: Tensor,
    gathered: Tensor,
}

/// The attention masks of a batch: each sequence's self-attention sees its own rows; its
/// cross-attention its own observation's encoder rows (and never padded ones).
struct Masks<'a> {
    self_attention: Mask<'a>,
    cross: Mask<'a>,
}

/// Whether DiT block `index` cross-attends to the encoder tokens (all do without interleaving,
/// else the even ones).
fn is_cross(c: &HeadSizes, index: usize) -> bool {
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

impl Scratch {
    fn new(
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
    fn actions(&self, horizon: usize) -> Result<Tensor> {
        Ok(self.sequence.slice_rows(self.first_action, horizon)?)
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
            Some(_) => Some((guidance::Saved::new(e, self, s.t)?, guidance::Transposed::new(e, self)?)),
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
        let features = if s.tau_written {
            &s.action_features[row]
        } else {
            let f = &s.action_features[0];
            self.copy_tau(rec, cond, row, f, s.batch)?;
            f
        };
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
