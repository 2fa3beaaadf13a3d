//! The Hugging Face `config.json` of a Qwen3-VL checkpoint and its `preprocessor_config.json`,
//! checked for what the engine supports. Both spellings of the rotary settings are read:
//! `rope_scaling` + `rope_theta` (transformers 4.x) and `rope_parameters` (5.x).

use crate::error::{LoadError, Result};
use crate::limits::{self, check};
use crate::preprocess::PreprocessConfig;
use serde::Deserialize;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct TextConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub vocab_size: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    /// Frequency counts per axis (t, h, w); assigned to frequency indices interleaved.
    pub mrope_section: [usize; 3],
}

#[derive(Clone, Debug, PartialEq)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub out_hidden_size: usize,
    pub num_position_embeddings: usize,
    pub patch_size: usize,
    pub spatial_merge_size: usize,
    pub temporal_patch_size: usize,
    pub deepstack_visual_indexes: Vec<usize>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Qwen3VlConfig {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
    pub tie_word_embeddings: bool,
}

#[derive(Deserialize)]
struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    mrope_section: Option<Vec<usize>>,
    mrope_interleaved: Option<bool>,
    rope_theta: Option<f64>,
}

#[derive(Deserialize)]
struct RawText {
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    vocab_size: usize,
    rms_norm_eps: Option<f64>,
    rope_theta: Option<f64>,
    rope_scaling: Option<RawRope>,
    rope_parameters: Option<RawRope>,
    hidden_act: Option<String>,
    attention_bias: Option<bool>,
}

#[derive(Deserialize)]
struct RawVision {
    depth: usize,
    hidden_size: usize,
    intermediate_size: usize,
    num_heads: usize,
    out_hidden_size: usize,
    num_position_embeddings: usize,
    patch_size: Option<usize>,
    spatial_merge_size: Option<usize>,
    temporal_patch_size: Option<usize>,
    in_channels: Option<usize>,
    hidden_act: Option<String>,
    deepstack_visual_indexes: Option<Vec<usize>>,
}

#[derive(Deserialize)]
struct RawConfig {
    model_type: Option<String>,
    text_config: RawText,
    vision_config: RawVision,
    image_token_id: Option<u32>,
    video_token_id: Option<u32>,
    vision_start_token_id: Option<u32>,
    vision_end_token_id: Option<u32>,
    tie_word_embeddings: Option<bool>,
}

fn unsupported(what: String) -> LoadError {
    LoadError::Config(format!("{what}; the engine runs Qwen3-VL (model_type `qwen3_vl`) checkpoints"))
}

impl Qwen3VlConfig {
    /// The deployed geometry: Qwen3-VL-2B-Instruct (docs/REFERENCE.md §2).
    pub fn qwen3_vl_2b() -> Qwen3VlConfig {
        Qwen3VlConfig {
            text: TextConfig {
                hidden_size: 2048,
                intermediate_size: 6144,
                num_hidden_layers: 28,
                num_attention_heads: 16,
                num_key_value_heads: 8,
                head_dim: 128,
                vocab_size: 151936,
                rms_norm_eps: 1e-6,
                rope_theta: 5_000_000.0,
                mrope_section: [24, 20, 20],
            },
            vision: VisionConfig {
                depth: 24,
                hidden_size: 1024,
                intermediate_size: 4096,
                num_heads: 16,
                out_hidden_size: 2048,
                num_position_embeddings: 2304,
                patch_size: 16,
                spatial_merge_size: 2,
                temporal_patch_size: 2,
                deepstack_visual_indexes: vec![5, 11, 17],
            },
            image_token_id: 151655,
            video_token_id: 151656,
            vision_start_token_id: 151652,
            vision_end_token_id: 151653,
            tie_word_embeddings: true,
        }
    }

    /// Read `config.json` from a checkpoint folder (or the file itself).
    pub fn open(path: &Path) -> Result<Qwen3VlConfig> {
        if !path.exists() {
            return Err(LoadError::Config(format!(
                "{} does not exist; pass a Hugging Face Qwen3-VL folder (config.json, model.safetensors, tokenizer.json)",
                path.display()
            )));
        }
        let file = if path.is_dir() { path.join("config.json") } else { path.to_path_buf() };
        let text = crate::files::read_text(&file, limits::MAX_TEXT_FILE_BYTES)
            .map_err(|e| LoadError::Config(format!("cannot read {}: {e}", file.display())))?;
        Qwen3VlConfig::parse(&text).map_err(|e| match e {
            LoadError::Config(m) => LoadError::Config(format!("{}: {m}", file.display())),
            other => other,
        })
    }

    /// The Hugging Face `config.json` for this configuration (transformers 4.57 spelling), as
    /// `save_pretrained` writes it; `parse` reads it back unchanged.
    pub fn to_json(&self) -> String {
        let (t, v) = (&self.text, &self.vision);
        let value = serde_json::json!({
            "architectures": ["Qwen3VLForConditionalGeneration"],
            "model_type": "qwen3_vl",
            "image_token_id": self.image_token_id,
            "video_token_id": self.video_token_id,
            "vision_start_token_id": self.vision_start_token_id,
            "vision_end_token_id": self.vision_end_token_id,
            "tie_word_embeddings": self.tie_word_embeddings,
            "text_config": {
                "model_type": "qwen3_vl_text",
                "hidden_act": "silu",
                "attention_bias": false,
                "hidden_size": t.hidden_size,
                "intermediate_size": t.intermediate_size,
                "num_hidden_layers": t.num_hidden_layers,
                "num_attention_heads": t.num_attention_heads,
                "num_key_value_heads": t.num_key_value_heads,
                "head_dim": t.head_dim,
                "vocab_size": t.vocab_size,
                "rms_norm_eps": t.rms_norm_eps,
                "rope_theta": t.rope_theta,
                "rope_scaling": {"rope_type": "default", "mrope_interleaved": true, "mrope_section": t.mrope_section},
            },
            "vision_config": {
                "model_type": "qwen3_vl",
                "hidden_act": "gelu_pytorch_tanh",
                "in_channels": 3,
                "depth": v.depth,
                "hidden_size": v.hidden_size,
                "intermediate_size": v.intermediate_size,
                "num_heads": v.num_heads,
                "out_hidden_size": v.out_hidden_size,
                "num_position_embeddings": v.num_position_embeddings,
                "patch_size": v.patch_size,
                "spatial_merge_size": v.spatial_merge_size,
                "temporal_patch_size": v.temporal_patch_size,
                "deepstack_visual_indexes": v.deepstack_visual_indexes,
            },
        });
        serde_json::to_string_pretty(&value).expect("a JSON value always serializes")
    }

    pub fn parse(json: &str) -> Result<Qwen3VlConfig> {
        let raw: RawConfig =
            serde_json::from_str(json).map_err(|e| LoadError::Config(format!("not a Qwen3-VL config: {e}")))?;
        if let Some(mt) = &raw.model_type {
            if mt != "qwen3_vl" {
                return Err(unsupported(format!("model_type is `{mt}`")));
            }
        }
        let t = raw.text_config;
        let v = raw.vision_config;
        check_sizes(&t, &v)?;
        let act = t.hidden_act.as_deref().unwrap_or("silu");
        if act != "silu" {
            return Err(unsupported(format!("text hidden_act `{act}` is not supported (only silu)")));
        }
        if t.attention_bias == Some(true) {
            return Err(unsupported("attention_bias = true is not supported".into()));
        }
        let vact = v.hidden_act.as_deref().unwrap_or("gelu_pytorch_tanh");
        if vact != "gelu_pytorch_tanh" {
            return Err(unsupported(format!("vision hidden_act `{vact}` is not supported (only gelu_pytorch_tanh)")));
        }
        if v.in_channels.unwrap_or(3) != 3 {
            return Err(unsupported("vision in_channels must be 3".into()));
        }
        let heads = t.num_attention_heads;
        let kv = t.num_key_value_heads.unwrap_or(heads);
        if heads == 0 || kv == 0 || !heads.is_multiple_of(kv) {
            return Err(LoadError::Config(format!("{heads} attention heads is not a multiple of {kv} KV heads")));
        }
        let head_dim = t.head_dim.unwrap_or(t.hidden_size / heads);
        check("text_config.head_dim", head_dim, 2, limits::MAX_HEAD_DIM)?;
        let rope = t.rope_parameters.as_ref().or(t.rope_scaling.as_ref());
        let rope_type = rope.and_then(|r| r.rope_type.clone().or(r.kind.clone())).unwrap_or_else(|| "default".into());
        if rope_type != "default" {
            return Err(unsupported(format!("rope_type `{rope_type}` is not supported (only default)")));
        }
        if rope.and_then(|r| r.mrope_interleaved) == Some(false) {
            return Err(unsupported("non-interleaved MRoPE (mrope_interleaved = false) is not supported".into()));
        }
        let section = rope.and_then(|r| r.mrope_section.clone()).unwrap_or_else(|| vec![24, 20, 20]);
        let mrope_section: [usize; 3] = section
            .as_slice()
            .try_into()
            .map_err(|_| LoadError::Config(format!("mrope_section {section:?} must have three entries (t, h, w)")))?;
        if mrope_section.iter().sum::<usize>() != head_dim / 2 {
            return Err(LoadError::Config(format!(
                "mrope_section {section:?} must sum to head_dim / 2 = {}",
                head_dim / 2
            )));
        }
        let rope_theta = rope.and_then(|r| r.rope_theta).or(t.rope_theta).unwrap_or(5_000_000.0);
        let grid = (v.num_position_embeddings as f64).sqrt() as usize;
        if grid * grid != v.num_position_embeddings {
            return Err(LoadError::Config(format!(
                "vision num_position_embeddings {} is not a square grid",
                v.num_position_embeddings
            )));
        }
        if v.num_heads == 0 || !v.hidden_size.is_multiple_of(v.num_heads) {
            return Err(LoadError::Config(format!(
                "vision hidden_size {} is not a multiple of {} heads",
                v.hidden_size, v.num_heads
            )));
        }
        let deepstack = v.deepstack_visual_indexes.unwrap_or_default();
        if let Some(&bad) = deepstack.iter().find(|&&i| i >= v.depth) {
            return Err(LoadError::Config(format!("deepstack index {bad} is past the vision depth {}", v.depth)));
        }
        if deepstack.len() > t.num_hidden_layers {
            return Err(LoadError::Config(format!(
                "{} deepstack features but only {} text layers to inject them into",
                deepstack.len(),
                t.num_hidden_layers
            )));
        }
        Ok(Qwen3VlConfig {
            text: TextConfig {
                hidden_size: t.hidden_size,
                intermediate_size: t.intermediate_size,
                num_hidden_layers: t.num_hidden_layers,
                num_attention_heads: heads,
                num_key_value_heads: kv,
                head_dim,
                vocab_size: t.vocab_size,
                rms_norm_eps: t.rms_norm_eps.unwrap_or(1e-6),
                rope_theta,
                mrope_section,
            },
            vision: VisionConfig {
                depth: v.depth,
                hidden_size: v.hidden_size,
                intermediate_size: v.intermediate_size,
                num_heads: v.num_heads,
                out_hidden_size: v.out_hidden_size,
                num_position_embeddings: v.num_position_embeddings,
                patch_size: v.patch_size.unwrap_or(16),
                spatial_merge_size: v.spatial_merge_size.unwrap_or(2),
                temporal_patch_size: v.temporal_patch_size.unwrap_or(2),
                deepstack_visual_indexes: deepstack,
            },
            image_token_id: raw.image_token_id.unwrap_or(151655),
            video_token_id: raw.video_token_id.unwrap_or(151656),
            vision_start_token_id: raw.vision_start_token_id.unwrap_or(151652),
            vision_end_token_id: raw.vision_end_token_id.unwrap_or(151653),
            tie_word_embeddings: raw.tie_word_embeddings.unwrap_or(false),
        })
    }
}

/// Every size of the two configs against [`crate::limits`], before anything is derived from them.
fn check_sizes(t: &RawText, v: &RawVision) -> Result<()> {
    use limits::{MAX_HEADS, MAX_LAYERS, MAX_MERGE_SIZE, MAX_PATCH_SIZE, MAX_VOCAB, MAX_WIDTH};
    let text = [
        ("hidden_size", t.hidden_size, MAX_WIDTH),
        ("intermediate_size", t.intermediate_size, MAX_WIDTH),
        ("num_hidden_layers", t.num_hidden_layers, MAX_LAYERS),
        ("num_attention_heads", t.num_attention_heads, MAX_HEADS),
        ("num_key_value_heads", t.num_key_value_heads.unwrap_or(1), MAX_HEADS),
        ("vocab_size", t.vocab_size, MAX_VOCAB),
    ];
    for (name, value, max) in text {
        check(&format!("text_config.{name}"), value, 1, max)?;
    }
    let vision = [
        ("depth", v.depth, MAX_LAYERS),
        ("hidden_size", v.hidden_size, MAX_WIDTH),
        ("intermediate_size", v.intermediate_size, MAX_WIDTH),
        ("num_heads", v.num_heads, MAX_HEADS),
        ("out_hidden_size", v.out_hidden_size, MAX_WIDTH),
        ("num_position_embeddings", v.num_position_embeddings, limits::MAX_POSITION_EMBEDDINGS),
        ("patch_size", v.patch_size.unwrap_or(16), MAX_PATCH_SIZE),
        ("spatial_merge_size", v.spatial_merge_size.unwrap_or(2), MAX_MERGE_SIZE),
        ("temporal_patch_size", v.temporal_patch_size.unwrap_or(2), MAX_MERGE_SIZE),
    ];
    for (name, value, max) in vision {
        check(&format!("vision_config.{name}"), value, 1, max)?;
    }
    let deepstack = v.deepstack_visual_indexes.as_ref().map_or(0, Vec::len);
    check("vision_config.deepstack_visual_indexes (entries)", deepstack, 0, MAX_LAYERS)?;
    if let Some(s) = t.rope_parameters.as_ref().or(t.rope_scaling.as_ref()).and_then(|r| r.mrope_section.as_ref()) {
        for &n in s {
            check("text_config mrope_section entry", n, 0, limits::MAX_HEAD_DIM)?;
        }
    }
    Ok(())
}

#[derive(Deserialize)]
struct RawSize {
    shortest_edge: Option<usize>,
    longest_edge: Option<usize>,
}

#[derive(Deserialize)]
struct RawPreprocessor {
    size: Option<RawSize>,
    min_pixels: Option<usize>,
    max_pixels: Option<usize>,
    patch_size: Option<usize>,
    temporal_patch_size: Option<usize>,
    merge_size: Option<usize>,
    image_mean: Option<[f32; 3]>,
    image_std: Option<[f32; 3]>,
    do_resize: Option<bool>,
    do_rescale: Option<bool>,
    do_normalize: Option<bool>,
    resample: Option<u32>,
    rescale_factor: Option<f64>,
}

impl PreprocessConfig {
    /// `preprocessor_config.json` of a checkpoint folder, or Qwen3-VL's defaults when there is none.
    pub fn open(dir: &Path) -> Result<PreprocessConfig> {
        let file = dir.join("preprocessor_config.json");
        if !file.exists() {
            return Ok(PreprocessConfig::default());
        }
        let text = crate::files::read_text(&file, limits::MAX_TEXT_FILE_BYTES)
            .map_err(|e| LoadError::Config(format!("cannot read {}: {e}", file.display())))?;
        PreprocessConfig::parse(&text).map_err(|e| match e {
            LoadError::Config(m) => LoadError::Config(format!("{}: {m}", file.display())),
            other => other,
        })
    }

    /// Parse the processor settings. The `size` dict wins over `min_pixels` / `max_pixels`, as in
    /// the fast processor.
    pub fn parse(json: &str) -> Result<PreprocessConfig> {
        let raw: RawPreprocessor =
            serde_json::from_str(json).map_err(|e| LoadError::Config(format!("not a preprocessor config: {e}")))?;
        for (flag, name) in
            [(raw.do_resize, "do_resize"), (raw.do_rescale, "do_rescale"), (raw.do_normalize, "do_normalize")]
        {
            if flag == Some(false) {
                return Err(LoadError::Config(format!("{name} = false is not supported")));
            }
        }
        if raw.resample.is_some_and(|r| r != 3) {
            return Err(LoadError::Config(format!(
                "resample = {} is not supported (only 3, bicubic, as Qwen3-VL uses)",
                raw.resample.unwrap_or_default()
            )));
        }
        if raw.rescale_factor.is_some_and(|f| (f * 255.0 - 1.0).abs() > 1e-9) {
            return Err(LoadError::Config("rescale_factor other than 1/255 is not supported".into()));
        }
        let d = PreprocessConfig::default();
        let size = raw.size.as_ref();
        let cfg = PreprocessConfig {
            patch_size: raw.patch_size.unwrap_or(d.patch_size),
            temporal_patch_size: raw.temporal_patch_size.unwrap_or(d.temporal_patch_size),
            merge_size: raw.merge_size.unwrap_or(d.merge_size),
            min_pixels: size.and_then(|s| s.shortest_edge).or(raw.min_pixels).unwrap_or(d.min_pixels),
            max_pixels: size.and_then(|s| s.longest_edge).or(raw.max_pixels).unwrap_or(d.max_pixels),
            image_mean: raw.image_mean.unwrap_or(d.image_mean),
            image_std: raw.image_std.unwrap_or(d.image_std),
        };
        check("patch_size", cfg.patch_size, 1, limits::MAX_PATCH_SIZE)?;
        check("merge_size", cfg.merge_size, 1, limits::MAX_MERGE_SIZE)?;
        check("temporal_patch_size", cfg.temporal_patch_size, 1, limits::MAX_MERGE_SIZE)?;
        check("min_pixels (size.shortest_edge)", cfg.min_pixels, 0, limits::MAX_IMAGE_PIXELS)?;
        check("max_pixels (size.longest_edge)", cfg.max_pixels, 1, limits::MAX_IMAGE_PIXELS)?;
        if cfg.min_pixels > cfg.max_pixels {
            return Err(LoadError::Config(format!(
                "min_pixels {} is above max_pixels {}",
                cfg.min_pixels, cfg.max_pixels
            )));
        }
        if cfg.image_std.iter().any(|&s| !s.is_finite() || s <= 0.0) || cfg.image_mean.iter().any(|m| !m.is_finite()) {
            return Err(LoadError::Config(format!(
                "image_mean {:?} and image_std {:?} must be finite, with std positive",
                cfg.image_mean, cfg.image_std
            )));
        }
        Ok(cfg)
    }

    /// The processor must cut the patches the vision tower was built for: its patch, merge and
    /// temporal sizes are the vision config's (a mismatch would feed the tower wrong patches).
    pub fn check_against(&self, vision: &crate::VisionConfig) -> Result<()> {
        let mine = (self.patch_size, self.merge_size, self.temporal_patch_size);
        let tower = (vision.patch_size, vision.spatial_merge_size, vision.temporal_patch_size);
        if mine != tower {
            return Err(LoadError::Config(format!(
                "preprocessor_config.json (patch_size {}, merge_size {}, temporal_patch_size {}) does not match \
                 config.json's vision tower (patch_size {}, spatial_merge_size {}, temporal_patch_size {}); \
                 the two files must come from the same checkpoint",
                mine.0, mine.1, mine.2, tower.0, tower.1, tower.2
            )));
        }
        Ok(())
    }
}
