//! The policy package's own files (docs/REFERENCE.md §12.2, §10.2): `policy_config.json` (architecture, which
//! VLM features feed the heads, adapter and head sizes, cameras, prompt, normalization) and
//! `dataset_statistics.json` (the statistics that turn normalized actions back into robot units).

use crate::error::{LoadError, Result};
use crate::limits::{self, check};
use serde::Deserialize;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Architecture {
    /// VLM → World Adapter → action expert reading only the world tokens.
    WorldTokens,
    /// The matched baseline: the action expert reads the VLM features directly.
    QwenGr00t,
}

/// Which VLM hidden states the heads read (docs/REFERENCE.md §6.7).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VlmFeatures {
    /// The residual stream after the last layer, before the final RMSNorm (starVLA + transformers 4.57).
    LastPrenorm,
    /// After the final RMSNorm (transformers 5.x semantics).
    LastNormed,
    /// The output of decoder layer N (0-based), GR00T-style.
    Layer(usize),
}

#[derive(Clone, Debug, PartialEq)]
pub struct AdapterSizes {
    pub num_queries: usize,
    pub num_layers: usize,
    pub hidden_size: usize,
    pub num_heads: usize,
    pub ffn_size: usize,
    pub norm_eps: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct HeadSizes {
    pub hidden_size: usize,
    pub num_heads: usize,
    pub num_layers: usize,
    pub ffn_size: usize,
    pub output_dim: usize,
    pub mlp_hidden_size: usize,
    pub interleave_self_attention: bool,
    pub num_future_tokens: usize,
    pub max_seq_len: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub action_horizon: usize,
    pub num_timestep_buckets: usize,
    pub num_inference_steps: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormMode {
    MinMax,
    Q99,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PolicyConfig {
    pub architecture: Architecture,
    pub vlm_features: VlmFeatures,
    pub world_adapter: AdapterSizes,
    pub action_head: HeadSizes,
    pub cameras: Vec<String>,
    /// Resize every view to (W, H) before the processor (training pipelines' `obs_image_size`).
    pub image_size: Option<[usize; 2]>,
    /// The prompt template; `{instruction}` is replaced by the instruction.
    pub prompt: String,
    pub normalization_mode: NormMode,
    pub statistics_file: String,
    /// Whether `action_normalization.stats` names the statistics file (then it must be there);
    /// false when `statistics_file` is the default, which may be absent.
    pub statistics_named: bool,
    pub statistics_dataset: Option<String>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum RawFeatures {
    Name(String),
    Layer { layer: usize },
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct RawAdapter {
    num_queries: Option<usize>,
    num_layers: Option<usize>,
    hidden_size: Option<usize>,
    num_heads: Option<usize>,
    ffn_size: Option<usize>,
    norm_eps: Option<f32>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct RawHead {
    hidden_size: Option<usize>,
    num_heads: Option<usize>,
    num_layers: Option<usize>,
    ffn_size: Option<usize>,
    output_dim: Option<usize>,
    mlp_hidden_size: Option<usize>,
    interleave_self_attention: Option<bool>,
    num_future_tokens: Option<usize>,
    max_seq_len: Option<usize>,
    action_dim: Option<usize>,
    state_dim: Option<usize>,
    action_horizon: Option<usize>,
    num_timestep_buckets: Option<usize>,
    num_inference_steps: Option<usize>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct RawNorm {
    mode: Option<String>,
    stats: Option<String>,
    dataset: Option<String>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct RawPolicy {
    architecture: Option<String>,
    vlm_features: Option<RawFeatures>,
    world_adapter: RawAdapter,
    action_head: RawHead,
    cameras: Option<Vec<String>>,
    image_size: Option<[usize; 2]>,
    prompt: Option<String>,
    action_normalization: RawNorm,
}

fn bad(m: String) -> LoadError {
    LoadError::Config(m)
}

impl PolicyConfig {
    pub fn open(dir: &Path) -> Result<PolicyConfig> {
        let file = dir.join("policy_config.json");
        let text = crate::files::read_text(&file, limits::MAX_TEXT_FILE_BYTES)
            .map_err(|e| bad(format!("cannot read {}: {e}", file.display())))?;
        PolicyConfig::parse(&text).map_err(|e| match e {
            LoadError::Config(m) => bad(format!("{}: {m}", file.display())),
            other => other,
        })
    }

    /// Parse `policy_config.json`; absent fields take the paper's defaults (docs/REFERENCE.md §12.2).
    pub fn parse(json: &str) -> Result<PolicyConfig> {
        let r: RawPolicy = serde_json::from_str(json).map_err(|e| bad(format!("not a policy config: {e}")))?;
        let architecture = match r.architecture.as_deref().unwrap_or("world_tokens") {
            "world_tokens" => Architecture::WorldTokens,
            "qwen_gr00t" => Architecture::QwenGr00t,
            other => return Err(bad(format!("architecture `{other}` is not one of world_tokens, qwen_gr00t"))),
        };
        let vlm_features = match r.vlm_features {
            None => VlmFeatures::LastPrenorm,
            Some(RawFeatures::Name(n)) => match n.as_str() {
                "last_prenorm" => VlmFeatures::LastPrenorm,
                "last_normed" => VlmFeatures::LastNormed,
                other => {
                    return Err(bad(format!(
                        "vlm_features `{other}` is not last_prenorm, last_normed or {{\"layer\": N}}"
                    )))
                }
            },
            Some(RawFeatures::Layer { layer }) => VlmFeatures::Layer(layer),
        };
        let a = r.world_adapter;
        let world_adapter = AdapterSizes {
            num_queries: a.num_queries.unwrap_or(256),
            num_layers: a.num_layers.unwrap_or(12),
            hidden_size: a.hidden_size.unwrap_or(2048),
            num_heads: a.num_heads.unwrap_or(8),
            ffn_size: a.ffn_size.unwrap_or(2048),
            norm_eps: a.norm_eps.unwrap_or(1e-5),
        };
        let h = r.action_head;
        let hidden = h.hidden_size.unwrap_or(768);
        let action_head = HeadSizes {
            hidden_size: hidden,
            num_heads: h.num_heads.unwrap_or(12),
            num_layers: h.num_layers.unwrap_or(16),
            ffn_size: h.ffn_size.unwrap_or(4 * hidden),
            output_dim: h.output_dim.unwrap_or(1024),
            mlp_hidden_size: h.mlp_hidden_size.unwrap_or(1024),
            interleave_self_attention: h.interleave_self_attention.unwrap_or(true),
            num_future_tokens: h.num_future_tokens.unwrap_or(32),
            max_seq_len: h.max_seq_len.unwrap_or(1024),
            action_dim: h.action_dim.unwrap_or(7),
            state_dim: h.state_dim.unwrap_or(0),
            action_horizon: h.action_horizon.unwrap_or(8),
            num_timestep_buckets: h.num_timestep_buckets.unwrap_or(1000),
            num_inference_steps: h.num_inference_steps.unwrap_or(4),
        };
        check_sizes(&world_adapter, &action_head)?;
        if action_head.ffn_size != 4 * hidden {
            return Err(bad(format!(
                "action_head.ffn_size {} must be 4 × hidden_size ({})",
                action_head.ffn_size,
                4 * hidden
            )));
        }
        if action_head.num_timestep_buckets != 1000 {
            return Err(bad("num_timestep_buckets other than 1000 is not supported".into()));
        }
        if action_head.num_inference_steps == 0 || action_head.action_horizon == 0 || action_head.action_dim == 0 {
            return Err(bad("num_inference_steps, action_horizon and action_dim must be positive".into()));
        }
        let prompt = r.prompt.unwrap_or_else(|| "{instruction}".into());
        if !prompt.contains("{instruction}") {
            return Err(bad(format!("prompt `{prompt}` has no {{instruction}} placeholder")));
        }
        let n = r.action_normalization;
        let normalization_mode = match n.mode.as_deref().unwrap_or("min_max") {
            "min_max" => NormMode::MinMax,
            "q99" => NormMode::Q99,
            other => return Err(bad(format!("action_normalization.mode `{other}` is not min_max or q99"))),
        };
        let cameras = r.cameras.unwrap_or_else(|| vec!["primary".into(), "wrist".into()]);
        check("cameras (entries)", cameras.len(), 1, limits::MAX_CAMERAS)?;
        if let Some([w, h]) = r.image_size {
            limits::check_image_size("image_size", w, h)?;
        }
        if let VlmFeatures::Layer(n) = vlm_features {
            check("vlm_features.layer", n, 0, limits::MAX_LAYERS)?;
        }
        Ok(PolicyConfig {
            architecture,
            vlm_features,
            world_adapter,
            action_head,
            cameras,
            image_size: r.image_size,
            prompt,
            normalization_mode,
            statistics_named: n.stats.is_some(),
            statistics_file: n.stats.unwrap_or_else(|| "dataset_statistics.json".into()),
            statistics_dataset: n.dataset,
        })
    }

    /// The prompt text for an instruction.
    pub fn prompt_for(&self, instruction: &str) -> String {
        self.prompt.replace("{instruction}", instruction)
    }
}

/// The adapter's and the head's sizes against [`crate::limits`] (zero where it makes no sense).
fn check_sizes(a: &AdapterSizes, h: &HeadSizes) -> Result<()> {
    use limits::{MAX_HEADS, MAX_LAYERS, MAX_TOKENS, MAX_WIDTH};
    let sizes = [
        ("world_adapter.num_queries", a.num_queries, 1, MAX_TOKENS),
        ("world_adapter.num_layers", a.num_layers, 0, MAX_LAYERS),
        ("world_adapter.hidden_size", a.hidden_size, 1, MAX_WIDTH),
        ("world_adapter.num_heads", a.num_heads, 1, MAX_HEADS),
        ("world_adapter.ffn_size", a.ffn_size, 1, MAX_WIDTH),
        ("action_head.hidden_size", h.hidden_size, 1, MAX_WIDTH),
        ("action_head.num_heads", h.num_heads, 1, MAX_HEADS),
        ("action_head.num_layers", h.num_layers, 1, MAX_LAYERS),
        ("action_head.ffn_size", h.ffn_size, 1, 4 * MAX_WIDTH),
        ("action_head.output_dim", h.output_dim, 1, MAX_WIDTH),
        ("action_head.mlp_hidden_size", h.mlp_hidden_size, 1, MAX_WIDTH),
        ("action_head.num_future_tokens", h.num_future_tokens, 0, MAX_TOKENS),
        ("action_head.max_seq_len", h.max_seq_len, 1, MAX_TOKENS),
        ("action_head.action_dim", h.action_dim, 1, limits::MAX_ACTION_DIM),
        ("action_head.state_dim", h.state_dim, 0, limits::MAX_ACTION_DIM),
        ("action_head.action_horizon", h.action_horizon, 1, limits::MAX_HORIZON),
        ("action_head.num_inference_steps", h.num_inference_steps, 1, limits::MAX_FLOW_STEPS),
    ];
    for (what, value, min, max) in sizes {
        check(what, value, min, max)?;
    }
    if !a.norm_eps.is_finite() || a.norm_eps <= 0.0 {
        return Err(bad(format!("world_adapter.norm_eps {} must be a positive number", a.norm_eps)));
    }
    Ok(())
}

/// Per-dimension action statistics of one dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionStatistics {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    /// false for dimensions left as they are (the gripper).
    pub mask: Vec<bool>,
}

#[derive(Deserialize)]
struct RawStats {
    min: Option<Vec<f32>>,
    max: Option<Vec<f32>>,
    q01: Option<Vec<f32>>,
    q99: Option<Vec<f32>>,
    mask: Option<Vec<bool>>,
}

impl ActionStatistics {
    /// Read the `action` statistics of `dataset` (or of the only dataset) from a
    /// `dataset_statistics.json`.
    pub fn parse(json: &str, dataset: Option<&str>, action_dim: usize) -> Result<ActionStatistics> {
        let v: serde_json::Value =
            serde_json::from_str(json).map_err(|e| bad(format!("dataset statistics: not JSON: {e}")))?;
        let obj = v.as_object().ok_or_else(|| bad("dataset statistics must be an object of datasets".into()))?;
        let entry = match dataset {
            Some(d) => obj.get(d).ok_or_else(|| {
                bad(format!(
                    "dataset `{d}` not in the statistics (has: {})",
                    obj.keys().cloned().collect::<Vec<_>>().join(", ")
                ))
            })?,
            None if obj.contains_key("action") => &v,
            None if obj.len() == 1 => obj.values().next().expect("one entry"),
            None => {
                return Err(bad(format!(
                    "the statistics hold {} datasets ({}); set action_normalization.dataset",
                    obj.len(),
                    obj.keys().cloned().collect::<Vec<_>>().join(", ")
                )))
            }
        };
        let raw: RawStats =
            serde_json::from_value(entry.get("action").cloned().ok_or_else(|| bad("no `action` statistics".into()))?)
                .map_err(|e| bad(format!("action statistics: {e}")))?;
        let get = |v: Option<Vec<f32>>, name: &str| -> Result<Vec<f32>> {
            let v = v.ok_or_else(|| bad(format!("action statistics lack `{name}`")))?;
            if v.len() != action_dim {
                return Err(bad(format!("action `{name}` has {} values for action_dim {action_dim}", v.len())));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(format!("action `{name}` holds a non-finite value")));
            }
            Ok(v)
        };
        let (min, max) = (get(raw.min, "min")?, get(raw.max, "max")?);
        let (q01, q99) = match (raw.q01, raw.q99) {
            (Some(a), Some(b)) => (get(Some(a), "q01")?, get(Some(b), "q99")?),
            _ => (min.clone(), max.clone()),
        };
        let mask = raw.mask.unwrap_or_else(|| vec![true; action_dim]);
        if mask.len() != action_dim {
            return Err(bad(format!("action `mask` has {} values for action_dim {action_dim}", mask.len())));
        }
        for (lo_name, hi_name, lo, hi) in [("min", "max", &min, &max), ("q01", "q99", &q01, &q99)] {
            if let Some(j) = (0..action_dim).find(|&j| lo[j] > hi[j]) {
                return Err(bad(format!(
                    "action `{lo_name}` {} is above `{hi_name}` {} in dimension {j}; the statistics are swapped \
                     or corrupt (un-normalizing with them would mirror the actions)",
                    lo[j], hi[j]
                )));
            }
        }
        Ok(ActionStatistics { min, max, q01, q99, mask })
    }

    /// Robot-unit actions (rows of action_dim) to the normalized range, the inverse of
    /// [`Self::unnormalize`]: x = 2·(a − lo)/(hi − lo) − 1 on the masked dimensions; a dimension
    /// whose bounds coincide (every action the same) maps to 0.
    pub fn normalize(&self, mode: NormMode, actions: &mut [f32]) {
        self.each_masked(mode, actions, |x, lo, hi| if hi > lo { 2.0 * (x - lo) / (hi - lo) - 1.0 } else { 0.0 });
    }

    /// Normalized actions (rows of action_dim) back to robot units:
    /// min_max: (x + 1)/2 · (max − min) + min; q99: (x + 1)/2 · (q99 − q01) + q01; masked-off
    /// dimensions unchanged.
    pub fn unnormalize(&self, mode: NormMode, actions: &mut [f32]) {
        self.each_masked(mode, actions, |x, lo, hi| (x + 1.0) / 2.0 * (hi - lo) + lo);
    }

    /// `f(value, lo, hi)` on every masked dimension of every row, with that dimension's bounds
    /// in `mode`.
    fn each_masked(&self, mode: NormMode, actions: &mut [f32], f: impl Fn(f32, f32, f32) -> f32) {
        let dim = self.mask.len();
        for row in actions.chunks_mut(dim) {
            for (j, x) in row.iter_mut().enumerate() {
                if !self.mask[j] {
                    continue;
                }
                let (lo, hi) = match mode {
                    NormMode::MinMax => (self.min[j], self.max[j]),
                    NormMode::Q99 => (self.q01[j], self.q99[j]),
                };
                *x = f(*x, lo, hi);
            }
        }
    }
}
