//! The World Tokens policy behind one call: a package folder (world-adapter.md layout) is loaded,
//! compiled once for a camera set, image size and maximum instruction length into one graph
//! (Qwen3-VL → World Adapter → DiT flow), and then `act` turns an observation into an action chunk
//! with one submit: write the inputs, replay, read back only the H × A actions.

use crate::action_expert::{ActionExpert, FlowIo};
use crate::error::{ModelError, Result};
use crate::qwen3vl::{positions, prompt, Text, TextIo, Vision, VisionFeatures, VisionIo};
use crate::world_adapter::WorldAdapter;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use worldtokens_engine::{DType, Engine, Graph, Tensor};
use worldtokens_loader::policy::{ActionStatistics, Architecture, PolicyConfig, VlmFeatures};
use worldtokens_loader::{resize_bicubic, Checkpoint, PreprocessConfig, Qwen3VlConfig, Resampler, Rgb8, Tokenizer};

/// A loaded policy package.
pub struct Policy {
    pub config: PolicyConfig,
    pub vlm: Qwen3VlConfig,
    pre: PreprocessConfig,
    tokenizer: Tokenizer,
    vision: Vision,
    text: Text,
    adapter: WorldAdapter,
    head: ActionExpert,
    stats: Option<ActionStatistics>,
}

/// One observation: the camera views in the package's camera order, the instruction, the state.
pub struct Observation<'a> {
    pub images: &'a [Rgb8],
    pub instruction: &'a str,
    pub state: Option<&'a [f32]>,
    /// (H × A) initial noise; `None` draws it from the compiled policy's seeded generator.
    pub noise: Option<&'a [f32]>,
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
    pub gpu_ms: Vec<(String, f64)>,
}

impl Policy {
    /// Load a source package: the Hugging Face Qwen3-VL files, `policy_config.json`,
    /// `policy.safetensors` and (optionally) `dataset_statistics.json`.
    pub fn load(e: &Engine, dir: &Path, dtype: DType) -> Result<Policy> {
        let config = PolicyConfig::open(dir)?;
        if config.architecture != Architecture::WorldTokens {
            return Err(ModelError::Input(
                "architecture `qwen_gr00t` is not supported by the engine yet; use world_tokens".into(),
            ));
        }
        let vlm = Qwen3VlConfig::open(dir)?;
        let pre = PreprocessConfig::open(dir)?;
        let tokenizer = Tokenizer::open(dir)?;
        let ck = Arc::new(Checkpoint::open(dir)?);
        let heads = Checkpoint::open(&dir.join("policy.safetensors"))?;
        let has_adapter = heads.names().iter().any(|n| n.starts_with("world_adapter."));
        if !has_adapter {
            return Err(ModelError::Input(
                "policy_config.json says architecture world_tokens but policy.safetensors has no world_adapter.* weights".into(),
            ));
        }
        let vision = Vision::load(e, &ck, &vlm.vision, dtype)?;
        let text = Text::load(e, ck.clone(), &vlm.text, dtype)?;
        let adapter = WorldAdapter::load(e, &heads, &config.world_adapter, vlm.text.hidden_size, dtype)?;
        let head = ActionExpert::load(e, &heads, &config.action_head, config.world_adapter.hidden_size, dtype)?;
        let stats_path = dir.join(&config.statistics_file);
        let stats = if stats_path.is_file() {
            let text = std::fs::read_to_string(&stats_path)
                .map_err(|err| ModelError::Input(format!("cannot read {}: {err}", stats_path.display())))?;
            Some(ActionStatistics::parse(&text, config.statistics_dataset.as_deref(), config.action_head.action_dim)?)
        } else {
            None
        };
        Ok(Policy { config, vlm, pre, tokenizer, vision, text, adapter, head, stats })
    }

    /// The view as the processor will see it (after the package's optional `image_size` resize).
    fn view(&self, img: &Rgb8) -> Rgb8 {
        match self.config.image_size {
            Some([w, h]) if (w, h) != (img.width, img.height) => resize_bicubic(img, w, h, Resampler::Pil),
            _ => img.clone(),
        }
    }

    /// Compile the control step for views of these sizes (W, H, one per camera), instructions of
    /// at most `max_instruction_tokens` tokens, and with or without a state.
    pub fn compile<'p>(
        &'p self,
        e: &Engine,
        view_sizes: &[(usize, usize)],
        max_instruction_tokens: usize,
        with_state: bool,
        seed: u64,
    ) -> Result<CompiledPolicy<'p>> {
        if view_sizes.len() != self.config.cameras.len() {
            return Err(ModelError::Input(format!(
                "the policy has {} cameras ({}) but {} view sizes were given",
                self.config.cameras.len(),
                self.config.cameras.join(", "),
                view_sizes.len()
            )));
        }
        let mut grids = Vec::new();
        for &(w, h) in view_sizes {
            let probe = Rgb8::new(w, h, vec![0; w * h * 3])?;
            grids.push(self.pre.patches(&self.view(&probe))?.grid_thw);
        }
        // The prompt with an empty instruction, to size the template; instructions are right-padded.
        let template = prompt::build(&self.tokenizer, &self.vlm, &grids, &self.config.prompt_for(""))?;
        let seq_len = template.input_ids.len() + max_instruction_tokens;
        let mut rec = e.recorder();
        let vio = self.vision.record(&mut rec, &grids)?;
        let feats = VisionFeatures {
            image_embeds: &vio.image_embeds,
            deepstack: &vio.deepstack,
            positions: &template.image_positions,
        };
        let last = match self.config.vlm_features {
            VlmFeatures::Layer(n) => Some(n),
            _ => None,
        };
        let tio = self.text.record(&mut rec, seq_len, Some(feats), false, last)?;
        let features = match self.config.vlm_features {
            VlmFeatures::LastNormed => tio.hidden_normed.clone(),
            _ => tio.hidden_prenorm.clone(),
        };
        let key_mask = e.upload_u32("policy.key_mask", &vec![1; seq_len])?;
        let aio = self.adapter.record(&mut rec, &features, Some(&key_mask))?;
        let fio =
            self.head.record(&mut rec, &aio.world_tokens, self.config.action_head.num_inference_steps, with_state)?;
        let out = rec.output(&fio.actions)?;
        let graph = rec.finish()?;
        let pad = self.tokenizer.token_id("<|endoftext|>").unwrap_or(0);
        Ok(CompiledPolicy {
            policy: self,
            view_sizes: view_sizes.to_vec(),
            grids,
            image_positions: template.image_positions,
            template_len: template.input_ids.len(),
            seq_len,
            pad,
            vio,
            tio,
            fio,
            key_mask,
            graph,
            out,
            rng: seed | 1,
        })
    }
}

/// A policy compiled for one camera set, image size and maximum instruction length.
pub struct CompiledPolicy<'p> {
    policy: &'p Policy,
    view_sizes: Vec<(usize, usize)>,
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
    rng: u64,
}

impl CompiledPolicy<'_> {
    /// Standard normal noise from a seeded splitmix64 + Box–Muller generator.
    fn gaussian(&mut self, n: usize) -> Vec<f32> {
        let mut next = || {
            self.rng = self.rng.wrapping_add(0x9e3779b97f4a7c15);
            let mut z = self.rng;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (u, v) = (next().max(f64::MIN_POSITIVE), next());
                ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
            })
            .collect()
    }

    /// Observation in, action chunk out. Errors leave the compiled policy usable.
    pub fn act(&mut self, e: &Engine, obs: &Observation) -> Result<ActionChunk> {
        let t0 = Instant::now();
        let p = self.policy;
        let hs = &p.config.action_head;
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
                return Err(ModelError::Input(format!(
                    "state has {} values, the policy expects {}",
                    s.len(),
                    hs.state_dim
                )))
            }
            (Some(s), Some(_)) if s.iter().any(|v| !v.is_finite()) => {
                return Err(ModelError::Input("state contains NaN or infinity".into()))
            }
            (None, Some(_)) => return Err(ModelError::Input("the policy was compiled with a state; give one".into())),
            (Some(_), None) => return Err(ModelError::Input("the policy was compiled without a state".into())),
            _ => {}
        }
        let noise = match obs.noise {
            Some(n) if n.len() != hs.action_horizon * hs.action_dim => {
                return Err(ModelError::Input(format!(
                    "noise has {} values, expected {}×{}",
                    n.len(),
                    hs.action_horizon,
                    hs.action_dim
                )))
            }
            Some(n) if n.iter().any(|v| !v.is_finite()) => {
                return Err(ModelError::Input("noise contains NaN or infinity".into()))
            }
            Some(n) => n.to_vec(),
            None => self.gaussian(hs.action_horizon * hs.action_dim),
        };
        let mut pixels = Vec::new();
        for img in obs.images {
            pixels.extend(p.pre.patches(&p.view(img))?.values);
        }
        let pr = prompt::build(&p.tokenizer, &p.vlm, &self.grids, &p.config.prompt_for(obs.instruction))?;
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
        let mut pos =
            positions::position_ids(&ids[..real], p.vlm.image_token_id, &self.grids, p.vlm.vision.spatial_merge_size)?;
        let next = pos.iter().flat_map(|v| v.iter()).copied().max().unwrap_or(-1) + 1;
        for axis in pos.iter_mut() {
            axis.extend((0..(self.seq_len - real) as i64).map(|k| next + k));
        }
        let mask: Vec<u32> = (0..self.seq_len).map(|i| (i < real) as u32).collect();
        e.write(&self.vio.pixel_values, &pixels)?;
        e.write(&self.tio.embeds, &p.text.embed(&ids)?)?;
        let (cos, sin) = positions::mrope_tables(&pos, &p.vlm.text);
        e.write(&self.tio.rope_cos, &cos)?;
        e.write(&self.tio.rope_sin, &sin)?;
        e.write_u32(&self.key_mask, &mask)?;
        e.write(&self.fio.noise, &noise)?;
        if let (Some(s), Some(t)) = (obs.state, &self.fio.state) {
            e.write(t, s)?;
        }
        let report = self.graph.run()?;
        let normalized = report.outputs[self.out].clone();
        let mut actions = normalized.clone();
        if let Some(stats) = &p.stats {
            stats.unnormalize(p.config.normalization_mode, &mut actions);
        }
        Ok(ActionChunk {
            actions,
            normalized,
            horizon: hs.action_horizon,
            action_dim: hs.action_dim,
            total_ms: t0.elapsed().as_secs_f64() * 1e3,
            gpu_ms: report.gpu_ms,
        })
    }
}
