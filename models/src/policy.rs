//! The World Tokens policy behind one call: a package folder (docs/REFERENCE.md §12.1) is loaded,
//! compiled once for a camera set, image size and maximum instruction length into one graph
//! (Qwen3-VL → World Adapter → DiT flow), and then `act` turns an observation into an action chunk
//! with one submit: write the inputs, replay, read back only the H × A actions.

pub use crate::action_expert::Schedule;
use crate::action_expert::{step_weights, ActionExpert, FlowIo, FlowOptions};
use crate::error::{ModelError, Result};
use crate::qwen3vl::{positions, prompt, Sequences, Text, TextIo, Vision, VisionFeatures, VisionIo};
use crate::world_adapter::WorldAdapter;
use std::path::Path;
use std::time::Instant;
use worldtokens_engine::kernels::FiniteFlag;
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::{DType, Engine, Graph, GraphStats, Tensor};
use worldtokens_loader::policy::{Architecture, PolicyConfig, VlmFeatures};
use worldtokens_loader::{resize_bicubic, ActionStatistics, Package, Resampler, Rgb8};

/// A loaded policy package.
pub struct Policy {
    /// Configs, tokenizer and statistics of the package (source folder or converted file).
    pub package: Package,
    /// The storage dtype of the weight matrices on the GPU.
    pub dtype: DType,
    vision: Vision,
    text: Text,
    /// `None` for the `qwen_gr00t` baseline.
    adapter: Option<WorldAdapter>,
    head: ActionExpert,
}

/// The initial noise a `seed` means everywhere (`act --seed`, a `seed` in a runtime `Request`,
/// Python's `seed=`): the first `len` standard normal samples of splitmix64 seeded with it, which
/// is also the noise the first step of a policy compiled with that seed starts from.
pub fn seeded_noise(seed: u64, len: usize) -> Vec<f32> {
    SplitMix64::new(seed).gaussians(len)
}

/// One observation: the camera views in the package's camera order, the instruction, the state.
#[derive(Clone, Copy)]
pub struct Observation<'a> {
    pub images: &'a [Rgb8],
    pub instruction: &'a str,
    pub state: Option<&'a [f32]>,
    /// (H × A) initial noise; `None` draws it from the compiled policy's seeded generator (its
    /// first step's noise is [`seeded_noise`] of `CompileOptions::seed`; each later step draws on).
    pub noise: Option<&'a [f32]>,
    /// Real-time chunking: guide the chunk towards the previous one's plan (a step compiled with
    /// `CompileOptions::guidance`); `None` is the plain flow.
    pub prefix: Option<Prefix<'a>>,
}

/// Real-time chunking's inputs (docs/REFERENCE.md §9.5): the previous chunk's plan for this
/// chunk's first rows, and how strongly to follow it.
#[derive(Clone, Copy, Debug)]
pub struct Prefix<'a> {
    /// (K × A) what the previous chunk planned for this chunk's rows 0..K, in robot units
    /// (1 ≤ K ≤ H).
    pub actions: &'a [f32],
    /// d: the actions that execute before this chunk arrives (a delay past `horizon` is
    /// `horizon`).
    pub delay: usize,
    /// P: rows from P on are not guided (P ≤ K).
    pub horizon: usize,
    pub schedule: Schedule,
    /// β, the largest guidance weight (5 in the method's reference), finite and ≥ 0.
    pub max_guidance: f32,
    /// The statistics `actions` are in (those this chunk is un-normalized with); `None`: the
    /// package's own (none: `actions` are already normalized).
    pub statistics: Option<&'a ActionStatistics>,
}

/// What `act` returns.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// H × A actions in robot units (un-normalized with the dataset statistics when present).
    pub actions: Vec<f32>,
    /// The same before un-normalization.
    pub normalized: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    /// CPU time of the whole call, and GPU time per part where the adapter has timestamps.
    pub total_ms: f64,
    /// The host's share: preparing the inputs (preprocessing, prompt, embeddings, writes), then
    /// encoding and submitting the one command buffer.
    pub host_ms: HostTimes,
    pub gpu_ms: Vec<(String, f64)>,
    /// The intermediate results, when compiled with `capture`.
    pub capture: Option<Capture>,
}

/// Where a control step's CPU time goes before the GPU runs.
#[derive(Clone, Copy, Debug, Default)]
pub struct HostTimes {
    /// Preprocessing, tokenization, embedding gather, position tables and input writes.
    pub prepare: f64,
    /// Recording and finishing the command buffer.
    pub encode: f64,
    /// The submit call.
    pub submit: f64,
}

/// What the heads were fed, for `act --dump` and stage-by-stage comparisons.
#[derive(Clone, Debug)]
pub struct Capture {
    /// (patches, C·T·P·P) preprocessed views.
    pub pixel_values: Vec<f32>,
    pub pixel_shape: [usize; 2],
    /// The prompt's token ids (without the right padding).
    pub input_ids: Vec<u32>,
    /// (prompt tokens, d_h) the VLM features the adapter (or the baseline's head) reads.
    pub features: Vec<f32>,
    pub feature_shape: [usize; 2],
    /// (K, d) world tokens (`world_tokens` architecture only).
    pub world_tokens: Option<(Vec<f32>, [usize; 2])>,
    /// (H × A) the initial noise the flow started from: the observation's, or the one drawn.
    pub noise: Vec<f32>,
}

/// How to compile a control step.
#[derive(Clone, Debug)]
pub struct CompileOptions {
    /// (W, H) of each camera's view, in the package's camera order.
    pub view_sizes: Vec<(usize, usize)>,
    /// The longest instruction, in tokens, the step accepts (the prompt is right-padded to it).
    pub max_instruction_tokens: usize,
    /// Whether observations carry a state (the policy must have a state encoder).
    pub with_state: bool,
    /// Seed of the noise generator used when an observation brings no noise.
    pub seed: u64,
    /// Euler steps; `None` = the package's `num_inference_steps`.
    pub steps: Option<usize>,
    /// Cache the conditioning (the deployed way); `false` recomputes it every flow step.
    pub cache_conditioning: bool,
    /// Also read back the VLM features and world tokens (costs a readback; for dumps and checks;
    /// batch 1 only).
    pub capture: bool,
    /// The most observations one step takes (`CompiledPolicy::act_batch`): one graph runs them
    /// together, every weight read once for all. A smaller batch runs on the same graph.
    pub batch: usize,
    /// Compile the guided flow of real-time chunking (observations may carry a `Prefix`; the
    /// head's backward pass is recorded in every flow step); batch 1.
    pub guidance: bool,
}

impl CompileOptions {
    /// Every size against the stated limits (`worldtokens_loader::limits`), before anything is
    /// allocated from it: the instruction length, the step count, the view sizes.
    pub fn check(&self) -> Result<()> {
        use worldtokens_loader::limits;
        let max = limits::MAX_INSTRUCTION_TOKENS;
        limits::check("the maximum instruction length (tokens)", self.max_instruction_tokens, 0, max)?;
        if let Some(steps) = self.steps {
            limits::check("the number of Euler steps", steps, 1, limits::MAX_FLOW_STEPS)?;
        }
        limits::check("the number of camera views", self.view_sizes.len(), 1, limits::MAX_CAMERAS)?;
        limits::check("the batch size", self.batch, 1, limits::MAX_BATCH)?;
        if self.capture && self.batch > 1 {
            return Err(ModelError::Input(
                "capture reads back one observation's features; compile it with batch 1".into(),
            ));
        }
        if self.guidance && self.batch > 1 {
            return Err(ModelError::Input(
                "the guided flow (a prefix) runs one observation per step; compile it with batch 1".into(),
            ));
        }
        for &(w, h) in &self.view_sizes {
            limits::check_image_size("a compiled view size", w, h)?;
        }
        Ok(())
    }

    /// Two-camera-style defaults for these view sizes: 64 instruction tokens, no state, seed 0,
    /// the package's step count, cached conditioning, no capture, batch 1.
    pub fn new(view_sizes: &[(usize, usize)]) -> CompileOptions {
        CompileOptions {
            view_sizes: view_sizes.to_vec(),
            max_instruction_tokens: 64,
            with_state: false,
            seed: 0,
            steps: None,
            cache_conditioning: true,
            capture: false,
            batch: 1,
            guidance: false,
        }
    }
}

impl Policy {
    /// The dtype the matrices run in: `requested` when given, else the one a converted file
    /// stores them in (so its load is a straight copy), else bf16.
    pub fn runtime_dtype(package: &Package, requested: Option<&str>) -> Result<DType> {
        match requested.or(package.stored_dtype.as_deref()) {
            Some(d) => Ok(DType::parse(d)?),
            None => Ok(DType::BF16),
        }
    }

    /// Load a source package folder or a converted file, matrices in `dtype`.
    pub fn load(e: &Engine, path: &Path, dtype: DType) -> Result<Policy> {
        Policy::from_package(e, Package::open(path)?, dtype)
    }

    /// Upload an opened package's weights. The architecture in `policy_config.json` is checked
    /// against the weights present.
    pub fn from_package(e: &Engine, package: Package, dtype: DType) -> Result<Policy> {
        let (config, vlm) = (&package.policy, &package.vlm);
        let heads = &package.policy_weights;
        let has_adapter = heads.names().iter().any(|n| n.starts_with("world_adapter."));
        let file = heads.paths().first().map(|p| p.display().to_string()).unwrap_or_default();
        match (config.architecture, has_adapter) {
            (Architecture::WorldTokens, false) => {
                return Err(ModelError::Input(format!(
                    "policy_config.json says architecture world_tokens but {file} has no world_adapter.* weights; \
                     a package without an adapter is the qwen_gr00t baseline"
                )))
            }
            (Architecture::QwenGr00t, true) => {
                return Err(ModelError::Input(format!(
                    "policy_config.json says architecture qwen_gr00t but {file} has world_adapter.* weights; \
                     set \"architecture\": \"world_tokens\""
                )))
            }
            _ => {}
        }
        let vision = Vision::load(e, &package.vlm_weights, &vlm.vision, dtype)?;
        let text = Text::load(e, package.vlm_weights.clone(), &vlm.text, dtype)?;
        let (adapter, encoder_dim) = match config.architecture {
            Architecture::WorldTokens => (
                Some(WorldAdapter::load(e, heads, &config.world_adapter, vlm.text.hidden_size, dtype)?),
                config.world_adapter.hidden_size,
            ),
            Architecture::QwenGr00t => (None, vlm.text.hidden_size),
        };
        let head = ActionExpert::load(e, heads, &config.action_head, encoder_dim, dtype)?;
        Ok(Policy { package, dtype, vision, text, adapter, head })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.package.policy
    }

    /// The view as the processor will see it (after the package's optional `image_size` resize).
    fn view(&self, img: &Rgb8) -> Rgb8 {
        match self.package.policy.image_size {
            Some([w, h]) if (w, h) != (img.width, img.height) => resize_bicubic(img, w, h, Resampler::Pil),
            _ => img.clone(),
        }
    }

    /// The (t, h, w) patch grid of each camera's view for these compiled view sizes.
    fn grids(&self, view_sizes: &[(usize, usize)]) -> Result<Vec<[usize; 3]>> {
        let cfg = &self.package.policy;
        if view_sizes.len() != cfg.cameras.len() {
            return Err(ModelError::Input(format!(
                "the policy has {} cameras ({}) but {} view sizes were given",
                cfg.cameras.len(),
                cfg.cameras.join(", "),
                view_sizes.len()
            )));
        }
        let mut grids = Vec::new();
        for &(w, h) in view_sizes {
            // The processor sees the package's `image_size` resize of the view, when it has one.
            let (vw, vh) = match cfg.image_size {
                Some([iw, ih]) if w > 0 && h > 0 => (iw, ih),
                _ => (w, h),
            };
            grids.push(self.package.preprocess.grid(vw, vh)?);
        }
        Ok(grids)
    }

    /// Compile the control step: one graph from pixels and token embeddings to the action chunk.
    pub fn compile<'p>(&'p self, e: &Engine, opts: &CompileOptions) -> Result<CompiledPolicy<'p>> {
        let (cfg, vlm) = (&self.package.policy, &self.package.vlm);
        opts.check()?;
        let grids = self.grids(&opts.view_sizes)?;
        let batch = opts.batch;
        // The prompt with an empty instruction, to size the template; instructions are right-padded.
        let template = prompt::build(&self.package.tokenizer, vlm, &grids, &cfg.prompt_for(""))?;
        let seq_len = template.input_ids.len().saturating_add(opts.max_instruction_tokens);
        let steps = opts.steps.unwrap_or(cfg.action_head.num_inference_steps);
        let checks = FiniteChecks::new(e, steps)?;
        let mut rec = e.recorder();
        // A batch is B observations' views in a row (each image its own attention segment), and
        // B prompts stacked row-wise; observation b's image tokens go to its own prompt's rows.
        let all_grids: Vec<[usize; 3]> = (0..batch).flat_map(|_| grids.iter().copied()).collect();
        let vio = self.vision.record_checked(&mut rec, &all_grids, checks.slot(VISION))?;
        let image_rows: Vec<usize> =
            (0..batch).flat_map(|b| template.image_positions.iter().map(move |p| b * seq_len + p)).collect();
        let feats =
            VisionFeatures { image_embeds: &vio.image_embeds, deepstack: &vio.deepstack, positions: &image_rows };
        let last = match cfg.vlm_features {
            VlmFeatures::Layer(n) => Some(n),
            _ => None,
        };
        let prompts = Sequences { len: seq_len, count: batch };
        let tio = self.text.record_checked(&mut rec, prompts, Some(feats), false, last, checks.slot(TEXT))?;
        let features = match cfg.vlm_features {
            VlmFeatures::LastNormed => tio.hidden_normed.clone(),
            _ => tio.hidden_prenorm.clone(),
        };
        let key_mask = e.upload_u32("policy.key_mask", &vec![1; batch * seq_len])?;
        let (fio, world_tokens) = self.record_heads(&mut rec, &features, &key_mask, opts, &checks)?;
        let out = rec.output(&fio.actions)?;
        let flags_out = rec.output(&checks.flags)?;
        let captured = match opts.capture {
            true => Some(CaptureSlots::record(&mut rec, &features, world_tokens.as_ref())?),
            false => None,
        };
        Ok(CompiledPolicy {
            policy: self,
            view_sizes: opts.view_sizes.clone(),
            batch,
            grids,
            image_positions: template.image_positions,
            template_len: template.input_ids.len(),
            seq_len,
            pad: self.package.tokenizer.token_id("<|endoftext|>").unwrap_or(0),
            vio,
            tio,
            fio,
            key_mask,
            graph: rec.finish()?,
            out,
            checks,
            flags_out,
            captured,
            rng: SplitMix64::new(opts.seed),
        })
    }

    /// The adapter (when the architecture has one) and the action expert's flow loop, reading the
    /// VLM `features` whose padded rows `key_mask` marks. Returns the world tokens too.
    fn record_heads(
        &self,
        rec: &mut worldtokens_engine::Recorder,
        features: &Tensor,
        key_mask: &Tensor,
        opts: &CompileOptions,
        checks: &FiniteChecks,
    ) -> Result<(FlowIo, Option<Tensor>)> {
        let (encoder, encoder_mask, world_tokens) = match &self.adapter {
            Some(adapter) => {
                let aio = adapter.record_checked(rec, features, Some(key_mask), opts.batch, checks.slot(ADAPTER))?;
                (aio.world_tokens.clone(), None, Some(aio.world_tokens))
            }
            // The baseline's head reads the padded prompt itself, so it masks the pads.
            None => (features.clone(), Some(key_mask), None),
        };
        let flow = FlowOptions {
            steps: checks.steps,
            with_state: opts.with_state,
            cache_conditioning: opts.cache_conditioning,
            encoder_mask,
            batch: opts.batch,
            guidance: opts.guidance,
        };
        Ok((self.head.record_checked(rec, &encoder, &flow, Some(&checks.flow_steps()?))?, world_tokens))
    }
}

/// The non-finite flags of a control step, one per stage, raised by every norm of the stage (they
/// read each row of the residual stream anyway, so the check costs one comparison per row): the
/// vision tower, the language model, the adapter, then one per flow step. The actions are checked
/// on the host, where they are read back anyway.
struct FiniteChecks {
    flags: Tensor,
    steps: usize,
}

const VISION: usize = 0;
const TEXT: usize = 1;
const ADAPTER: usize = 2;
const FLOW: usize = 3;

impl FiniteChecks {
    fn new(e: &Engine, steps: usize) -> Result<FiniteChecks> {
        Ok(FiniteChecks { flags: e.zeros("policy.finite_flags", &[1, FLOW + steps])?, steps })
    }

    fn slot(&self, slot: usize) -> Option<FiniteFlag<'_>> {
        Some(FiniteFlag { flags: &self.flags, slot })
    }

    /// The flow steps' flags, slot k for step k.
    fn flow_steps(&self) -> Result<Tensor> {
        Ok(self.flags.slice_cols(FLOW, self.steps)?)
    }

    /// The first stage whose flag is raised, in the order the step computes them.
    fn first_raised(&self, flags: &[f32], actions: &[f32]) -> Option<String> {
        if let Some(i) = flags.iter().position(|&f| f != 0.0) {
            return Some(match i {
                VISION => "the vision tower".to_string(),
                TEXT => "the language model (the VLM features)".to_string(),
                ADAPTER => "the World Adapter (the world tokens)".to_string(),
                k => format!("flow step {} of {} of the action expert (check the state)", k - FLOW, self.steps),
            });
        }
        actions.iter().any(|a| !a.is_finite()).then(|| "the actions (the action decoder's output)".to_string())
    }
}

/// Where the captured tensors are among the graph's outputs, and their shapes.
struct CaptureSlots {
    features: usize,
    feature_shape: Vec<usize>,
    world_tokens: Option<(usize, Vec<usize>)>,
}

impl CaptureSlots {
    fn record(
        rec: &mut worldtokens_engine::Recorder,
        features: &Tensor,
        world_tokens: Option<&Tensor>,
    ) -> Result<Self> {
        Ok(CaptureSlots {
            features: rec.output(features)?,
            feature_shape: features.shape().to_vec(),
            world_tokens: match world_tokens {
                Some(w) => Some((rec.output(w)?, w.shape().to_vec())),
                None => None,
            },
        })
    }
}

/// A policy compiled for one camera set, image size and maximum instruction length.
pub struct CompiledPolicy<'p> {
    policy: &'p Policy,
    view_sizes: Vec<(usize, usize)>,
    /// The most observations a step takes.
    batch: usize,
    grids: Vec<[usize; 3]>,
    image_positions: Vec<usize>,
    /// Prompt tokens around an empty instruction.
    template_len: usize,
    seq_len: usize,
    pad: u32,
    vio: VisionIo,
    tio: TextIo,
    fio: FlowIo,
    key_mask: Tensor,
    graph: Graph,
    out: usize,
    checks: FiniteChecks,
    /// Output slot of the flags.
    flags_out: usize,
    /// Output slots of the features and world tokens when capturing.
    captured: Option<CaptureSlots>,
    rng: SplitMix64,
}

/// One observation turned into the graph's inputs.
struct Row {
    pixels: Vec<f32>,
    /// The right-padded prompt and its real length.
    ids: Vec<u32>,
    real: usize,
    /// The prompt's token embeddings and MRoPE tables.
    embeds: Vec<f32>,
    cos: Vec<f32>,
    sin: Vec<f32>,
}

impl CompiledPolicy<'_> {
    /// Dispatches, passes, submits and weight bytes of one control step.
    pub fn stats(&self) -> GraphStats {
        self.graph.stats()
    }

    /// The most observations one step takes (`CompileOptions::batch`).
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Observation in, action chunk out. Errors leave the compiled policy usable.
    pub fn act(&mut self, e: &Engine, obs: &Observation) -> Result<ActionChunk> {
        let mut chunks = self.act_batch(e, std::slice::from_ref(obs))?;
        Ok(chunks.remove(0))
    }

    /// Up to `batch` observations in, one action chunk each, in order, from one submit. Each
    /// observation is checked before anything runs (an error names it); rows of the compiled
    /// batch beyond the observations given repeat the last one, and their results are dropped.
    /// A row's chunk does not depend on the other rows. Errors leave the compiled policy usable.
    pub fn act_batch(&mut self, e: &Engine, obs: &[Observation]) -> Result<Vec<ActionChunk>> {
        let t0 = Instant::now();
        if obs.is_empty() || obs.len() > self.batch {
            return Err(ModelError::Input(format!(
                "{} observations given; this step was compiled for 1 to {}",
                obs.len(),
                self.batch
            )));
        }
        let in_row = |i: usize| {
            let batched = self.batch > 1;
            move |err: ModelError| match err {
                ModelError::Input(m) if batched => ModelError::Input(format!("observation {i}: {m}")),
                other => other,
            }
        };
        for (i, o) in obs.iter().enumerate() {
            self.check(o).and_then(|_| self.check_noise(o.noise)).map_err(in_row(i))?;
        }
        // A guided step takes one observation; a prefix elsewhere in a batch is refused, not ignored.
        if let Some(i) = obs.iter().skip(1).position(|o| o.prefix.is_some()) {
            return Err(ModelError::Input(format!(
                "observation {}: a prefix (real-time chunking) runs one observation per step",
                i + 1
            )));
        }
        let prefix = self.prefix_inputs(obs[0].prefix)?;
        let rows = obs.iter().enumerate().map(|(i, o)| self.row(o).map_err(in_row(i))).collect::<Result<Vec<_>>>()?;
        // Drawn only once every row is known good, so a refused batch draws nothing.
        let noises: Vec<Vec<f32>> = obs.iter().map(|o| self.noise(o.noise)).collect();
        self.write_inputs(e, obs, &rows, &noises)?;
        if let (Some(g), Some((y, w))) = (&self.fio.guidance, &prefix) {
            e.write(&g.prefix, y)?;
            e.write(&g.weights, w)?;
        }
        e.write(&self.checks.flags, &vec![0.0; self.checks.flags.len()])?;
        let prepare = t0.elapsed().as_secs_f64() * 1e3;
        let report = self.graph.run()?;
        let p = self.policy;
        let all = &report.outputs[self.out];
        if let Some(stage) =
            self.checks.first_raised(&report.outputs[self.flags_out], &all[..obs.len() * self.chunk_len()])
        {
            let which = if self.batch > 1 { " of this batch" } else { "" };
            return Err(ModelError::NonFinite(format!(
                "a NaN or an infinity first appeared in {stage}{which}; no actions are returned from this step"
            )));
        }
        let hs = &p.package.policy.action_head;
        let total_ms = t0.elapsed().as_secs_f64() * 1e3;
        let host_ms = HostTimes { prepare, encode: report.encode_ms, submit: report.submit_ms };
        let mut chunks = Vec::with_capacity(obs.len());
        for (i, (row, noise)) in rows.into_iter().zip(noises).enumerate() {
            let normalized = all[i * self.chunk_len()..(i + 1) * self.chunk_len()].to_vec();
            let mut actions = normalized.clone();
            if let Some(stats) = &p.package.statistics {
                stats.unnormalize(p.package.policy.normalization_mode, &mut actions);
            }
            chunks.push(ActionChunk {
                actions,
                normalized,
                horizon: hs.action_horizon,
                action_dim: hs.action_dim,
                total_ms,
                host_ms,
                capture: self.capture(&report.outputs, row, noise),
                gpu_ms: report.gpu_ms.clone(),
            });
        }
        Ok(chunks)
    }

    /// Values of one chunk (H × A).
    fn chunk_len(&self) -> usize {
        let hs = &self.policy.package.policy.action_head;
        hs.action_horizon * hs.action_dim
    }

    /// The observation fits what was compiled: cameras, view sizes, state.
    fn check(&self, obs: &Observation) -> Result<()> {
        let hs = &self.policy.package.policy.action_head;
        if obs.images.len() != self.view_sizes.len() {
            return Err(ModelError::Input(format!(
                "{} images given; the policy was compiled for {} cameras",
                obs.images.len(),
                self.view_sizes.len()
            )));
        }
        for (i, (img, &(w, h))) in obs.images.iter().zip(&self.view_sizes).enumerate() {
            if (img.width, img.height) != (w, h) {
                return Err(ModelError::Input(format!(
                    "image {i} is {}×{} but the policy was compiled for {w}×{h}; compile again for this size",
                    img.width, img.height
                )));
            }
        }
        match (obs.state, &self.fio.state) {
            (Some(s), Some(_)) if s.len() != hs.state_dim => {
                Err(ModelError::Input(format!("state has {} values, the policy expects {}", s.len(), hs.state_dim)))
            }
            (Some(s), Some(_)) if s.iter().any(|v| !v.is_finite()) => {
                Err(ModelError::Input("state contains NaN or infinity".into()))
            }
            (None, Some(_)) => Err(ModelError::Input("the policy was compiled with a state; give one".into())),
            (Some(_), None) => Err(ModelError::Input("the policy was compiled without a state".into())),
            _ => Ok(()),
        }
    }

    /// The guided flow's inputs for this prefix, checked: the normalized prefix Y (H × A, zero
    /// past its rows) and every step's row weights; all zero without a prefix (the plain flow).
    fn prefix_inputs(&self, prefix: Option<Prefix>) -> Result<Option<(Vec<f32>, Vec<f32>)>> {
        let Some(g) = &self.fio.guidance else {
            return match prefix {
                Some(_) => Err(ModelError::Input(
                    "a prefix (real-time chunking) needs a step compiled with guidance (CompileOptions::guidance)"
                        .into(),
                )),
                None => Ok(None),
            };
        };
        let hs = &self.policy.package.policy.action_head;
        let (h, a) = (hs.action_horizon, hs.action_dim);
        let steps = g.corrections.len();
        let Some(p) = prefix else { return Ok(Some((vec![0.0; h * a], vec![0.0; steps * h * a]))) };
        if p.actions.is_empty() || p.actions.len() % a != 0 || p.actions.len() > h * a {
            return Err(ModelError::Input(format!(
                "the prefix has {} values; it must be K × {a} (the action dimension) with 1 ≤ K ≤ {h} (the chunk's rows)",
                p.actions.len()
            )));
        }
        if p.actions.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Input("the prefix contains NaN or infinity".into()));
        }
        let k = p.actions.len() / a;
        if p.horizon > k {
            return Err(ModelError::Input(format!(
                "the prefix horizon is {} but the prefix has {k} rows; it must be at most the rows given",
                p.horizon
            )));
        }
        if !p.max_guidance.is_finite() || p.max_guidance < 0.0 {
            return Err(ModelError::Input(format!(
                "the maximum guidance weight is {}; it must be finite and ≥ 0",
                p.max_guidance
            )));
        }
        let mut y = p.actions.to_vec();
        if let Some(stats) = p.statistics.or(self.policy.package.statistics.as_ref()) {
            stats.normalize(self.policy.package.policy.normalization_mode, &mut y);
        }
        y.resize(h * a, 0.0);
        let w = step_weights(p.schedule, p.delay, p.horizon, h, a, steps, p.max_guidance as f64);
        Ok(Some((y, w)))
    }

    /// Given noise must have the chunk's size and be finite.
    fn check_noise(&self, given: Option<&[f32]>) -> Result<()> {
        let hs = &self.policy.package.policy.action_head;
        match given {
            Some(v) if v.len() != self.chunk_len() => Err(ModelError::Input(format!(
                "noise has {} values, expected {}×{}",
                v.len(),
                hs.action_horizon,
                hs.action_dim
            ))),
            Some(v) if v.iter().any(|x| !x.is_finite()) => {
                Err(ModelError::Input("noise contains NaN or infinity".into()))
            }
            _ => Ok(()),
        }
    }

    /// The given noise (checked), or standard normal noise from the seeded generator.
    fn noise(&mut self, given: Option<&[f32]>) -> Vec<f32> {
        match given {
            Some(v) => v.to_vec(),
            None => self.rng.gaussians(self.chunk_len()),
        }
    }

    /// The instruction's prompt, right-padded to the compiled length, and its real length.
    fn prompt(&self, instruction: &str) -> Result<(Vec<u32>, usize)> {
        let p = &self.policy.package;
        let pr = prompt::build(&p.tokenizer, &p.vlm, &self.grids, &p.policy.prompt_for(instruction))?;
        if pr.input_ids.len() > self.seq_len {
            return Err(ModelError::Input(format!(
                "the instruction needs {} tokens but the policy was compiled for at most {}; compile with a larger maximum",
                pr.input_ids.len() - self.template_len,
                self.seq_len - self.template_len
            )));
        }
        debug_assert_eq!(pr.image_positions, self.image_positions);
        // Right padding: the LM is causal, so real tokens never see the pads, and the pads are
        // masked out of the adapter's cross-attention.
        let real = pr.input_ids.len();
        let mut ids = pr.input_ids;
        ids.resize(self.seq_len, self.pad);
        Ok((ids, real))
    }

    /// One observation's inputs: its preprocessed views, its right-padded prompt and the
    /// prompt's positions and key mask.
    fn row(&self, obs: &Observation) -> Result<Row> {
        let p = self.policy;
        let vlm = &p.package.vlm;
        let mut pixels = Vec::new();
        for img in obs.images {
            pixels.extend(p.package.preprocess.patches(&p.view(img))?.values);
        }
        let (ids, real) = self.prompt(obs.instruction)?;
        let mut pos =
            positions::position_ids(&ids[..real], vlm.image_token_id, &self.grids, vlm.vision.spatial_merge_size)?;
        // The pads continue the last position one by one, as plain text would.
        let next = pos.iter().flat_map(|v| v.iter()).copied().max().unwrap_or(-1) + 1;
        for axis in pos.iter_mut() {
            axis.extend((0..(self.seq_len - real) as i64).map(|k| next + k));
        }
        let (cos, sin) = positions::mrope_tables(&pos, &vlm.text);
        let embeds = p.text.embed(&ids)?;
        Ok(Row { pixels, ids, real, embeds, cos, sin })
    }

    /// Write every input of the graph: the rows' data in order, the compiled rows past them
    /// repeating the last (their results are dropped).
    fn write_inputs(&self, e: &Engine, obs: &[Observation], rows: &[Row], noises: &[Vec<f32>]) -> Result<()> {
        let row = |b: usize| &rows[b.min(rows.len() - 1)];
        let all =
            |f: &dyn Fn(&Row) -> &[f32]| -> Vec<f32> { (0..self.batch).flat_map(|b| f(row(b)).to_vec()).collect() };
        e.write(&self.vio.pixel_values, &all(&|r| &r.pixels))?;
        e.write(&self.tio.embeds, &all(&|r| &r.embeds))?;
        e.write(&self.tio.rope_cos, &all(&|r| &r.cos))?;
        e.write(&self.tio.rope_sin, &all(&|r| &r.sin))?;
        let mask: Vec<u32> =
            (0..self.batch).flat_map(|b| (0..self.seq_len).map(move |i| (i < row(b).real) as u32)).collect();
        e.write_u32(&self.key_mask, &mask)?;
        let noise: Vec<f32> = (0..self.batch).flat_map(|b| noises[b.min(noises.len() - 1)].clone()).collect();
        e.write(&self.fio.noise, &noise)?;
        if let Some(t) = &self.fio.state {
            let states: Vec<f32> =
                (0..self.batch).flat_map(|b| obs[b.min(obs.len() - 1)].state.unwrap_or(&[]).to_vec()).collect();
            e.write(t, &states)?;
        }
        Ok(())
    }

    /// The captured intermediate results, when compiled with `capture`.
    fn capture(&self, outputs: &[Vec<f32>], inputs: Row, noise: Vec<f32>) -> Option<Capture> {
        let slots = self.captured.as_ref()?;
        let (d, real) = (slots.feature_shape[1], inputs.real);
        let patch_dim = self.policy.package.preprocess.patch_dim();
        Some(Capture {
            pixel_shape: [inputs.pixels.len() / patch_dim, patch_dim],
            pixel_values: inputs.pixels,
            input_ids: inputs.ids[..real].to_vec(),
            // Only the real prompt rows: the pads are not part of the reference's input.
            features: outputs[slots.features][..real * d].to_vec(),
            feature_shape: [real, d],
            world_tokens: slots.world_tokens.as_ref().map(|(w, s)| (outputs[*w].clone(), [s[0], s[1]])),
            noise,
        })
    }
}
