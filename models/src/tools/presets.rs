//! Random-weight policy packages in the real layout and key names (`worldtokens synth`, the
//! built-in default policy, benchmarks). Three documented geometries:
//!
//! | preset | VLM | World Adapter | action expert |
//! |---|---|---|---|
//! | `full`  | Qwen3-VL-2B (ViT 1024×24, LM 2048×28, vocab 151,936) | 256 queries × 2048, 12 blocks, 8 heads | DiT-B: 768 × 16 blocks, 12 heads |
//! | `small` | ViT 128×4, LM 256×4 (vocab 2,074) | 64 × 256, 4 blocks | 128 × 8 blocks, 4 heads |
//! | `tiny`  | ViT 32×2, LM 64×2 (vocab 2,074) | 16 × 64, 2 blocks | 64 × 4 blocks, 4 heads |
//!
//! All three: two cameras (`primary`, `wrist`) resized to 224×224, 7-D actions, an 8-action chunk,
//! 4 Euler steps, interleaved cross/self DiT. `small` and `tiny` also have a 7-D state encoder.
//! The tokenizer is the real Qwen BPE restricted to its first 2,048 merges (the project's
//! tokenizer fixture) with the 26 special tokens right after the 2,048 ranks (`full` keeps the real
//! 151,936-row vocabulary; only its special-token ids differ from the real checkpoint's). The weights are random:
//! nothing these packages compute means anything, and every tool that uses them says so.

use super::synth::random_checkpoint_with;
use crate::action_expert;
use crate::error::{ModelError, Result};
use crate::layers::WeightSpec;
use crate::qwen3vl::manifest::manifest;
use crate::world_adapter;
use std::path::Path;
use worldtokens_loader::package::RANDOM_WEIGHTS;
use worldtokens_loader::policy::PolicyConfig;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_loader::{Qwen3VlConfig, TextConfig, VisionConfig};

/// Two real photos bundled as sample camera views (models/assets/README.md), for the built-in
/// policy, benchmarks and examples: a 224×224 one and a 300×200 one.
const PRIMARY: &[u8] = include_bytes!("../../assets/primary_224x224.png");
const WRIST: &[u8] = include_bytes!("../../assets/wrist_300x200.png");
/// The instruction sample observations carry.
pub const SAMPLE_INSTRUCTION: &str = "put the black bowl on the plate";

/// The two bundled sample views, decoded.
pub fn sample_views() -> Vec<worldtokens_loader::Rgb8> {
    [PRIMARY, WRIST]
        .iter()
        .map(|b| worldtokens_loader::Rgb8::decode(b).expect("the bundled sample views are valid PNGs"))
        .collect()
}

/// The reduced Qwen tokenizer (tests/fixtures/tokenizer, made by generate_tokenizer.py).
const TOKENIZER: &str = include_str!("../../../tests/fixtures/tokenizer/qwen-2048/tokenizer.json");
/// Ranks in the reduced tokenizer; its special tokens follow.
const RANKS: u32 = 2048;

pub const PRESETS: [&str; 3] = ["full", "small", "tiny"];

/// A package geometry.
#[derive(Clone, Debug)]
pub struct Preset {
    pub name: &'static str,
    pub about: &'static str,
    pub vlm: Qwen3VlConfig,
    pub policy: PolicyConfig,
    /// `policy_config.json` as written.
    pub policy_json: String,
    /// Heavy-tailed matrices (`synth --outliers`); none by default.
    pub outliers: Option<super::synth::Outliers>,
}

fn policy_json(adapter: [usize; 5], head: [usize; 7], state_dim: usize) -> String {
    let [queries, layers, width, heads, ffn] = adapter;
    let [d, dheads, dlayers, output, mlp, future, max_seq] = head;
    let v = serde_json::json!({
        "architecture": "world_tokens",
        "vlm_features": "last_prenorm",
        "world_adapter": {"num_queries": queries, "num_layers": layers, "hidden_size": width, "num_heads": heads,
                          "ffn_size": ffn, "norm_eps": 1e-5},
        "action_head": {"hidden_size": d, "num_heads": dheads, "num_layers": dlayers, "ffn_size": 4 * d,
                        "output_dim": output, "mlp_hidden_size": mlp, "interleave_self_attention": true,
                        "num_future_tokens": future, "max_seq_len": max_seq, "action_dim": 7, "state_dim": state_dim,
                        "action_horizon": 8, "num_timestep_buckets": 1000, "num_inference_steps": 4},
        "cameras": ["primary", "wrist"],
        "image_size": [224, 224],
        "prompt": "{instruction}",
        "action_normalization": {"mode": "min_max", "stats": "dataset_statistics.json", "dataset": null},
        "worldtokens": format!("{RANDOM_WEIGHTS} preset); nothing this policy outputs means anything")
    });
    serde_json::to_string_pretty(&v).expect("a JSON value always serializes")
}

fn scaled_vlm(vision: [usize; 4], text: [usize; 5], deepstack: Vec<usize>) -> Qwen3VlConfig {
    let [vd, vdepth, vheads, vffn] = vision;
    let [td, tlayers, theads, tkv, tffn] = text;
    let head_dim = td / theads;
    // MRoPE frequencies split t:h:w in the 2B model's proportions (24:20:20).
    let q = head_dim / 2;
    let (t, h) = (q * 3 / 8, q * 5 / 16);
    Qwen3VlConfig {
        text: TextConfig {
            hidden_size: td,
            intermediate_size: tffn,
            num_hidden_layers: tlayers,
            num_attention_heads: theads,
            num_key_value_heads: tkv,
            head_dim,
            vocab_size: RANKS as usize + 26,
            rms_norm_eps: 1e-6,
            rope_theta: 5_000_000.0,
            mrope_section: [t, h, q - t - h],
        },
        vision: VisionConfig {
            depth: vdepth,
            hidden_size: vd,
            intermediate_size: vffn,
            num_heads: vheads,
            out_hidden_size: td,
            num_position_embeddings: 2304,
            patch_size: 16,
            spatial_merge_size: 2,
            temporal_patch_size: 2,
            deepstack_visual_indexes: deepstack,
        },
        image_token_id: RANKS + 12,
        video_token_id: RANKS + 13,
        vision_start_token_id: RANKS + 9,
        vision_end_token_id: RANKS + 10,
        tie_word_embeddings: true,
    }
}

/// The special-token ids of the reduced tokenizer: right after its 2,048 ranks.
fn reduced_ids(cfg: Qwen3VlConfig) -> Qwen3VlConfig {
    Qwen3VlConfig {
        image_token_id: RANKS + 12,
        video_token_id: RANKS + 13,
        vision_start_token_id: RANKS + 9,
        vision_end_token_id: RANKS + 10,
        ..cfg
    }
}

/// The preset called `name`.
pub fn preset(name: &str) -> Result<Preset> {
    let (about, vlm, json) = match name {
        "full" => (
            "the paper's geometry: Qwen3-VL-2B, a 256 × 2048 World Adapter with 12 blocks, a DiT-B action expert",
            // The token ids of the reduced tokenizer (a tokenizer.json cannot leave a gap between
            // its vocabulary and its special tokens); the vocabulary keeps its real 151,936 rows.
            Qwen3VlConfig { ..reduced_ids(Qwen3VlConfig::qwen3_vl_2b()) },
            policy_json([256, 12, 2048, 8, 2048], [768, 12, 16, 1024, 1024, 32, 1024], 0),
        ),
        "small" => (
            "a scaled-down policy that runs in seconds on a software adapter (the built-in default)",
            scaled_vlm([128, 4, 4, 256], [256, 4, 4, 2, 512], vec![1, 2]),
            policy_json([64, 4, 256, 4, 256], [128, 4, 8, 128, 128, 32, 64], 7),
        ),
        "tiny" => (
            "the smallest complete policy, for tests",
            scaled_vlm([32, 2, 2, 64], [64, 2, 4, 2, 128], vec![0]),
            policy_json([16, 2, 64, 4, 64], [64, 4, 4, 32, 64, 8, 16], 7),
        ),
        other => {
            return Err(ModelError::Input(format!("unknown preset `{other}`; the presets are {}", PRESETS.join(", "))))
        }
    };
    let policy = PolicyConfig::parse(&json)?;
    Ok(Preset {
        name: PRESETS.iter().find(|p| **p == name).expect("matched above"),
        about,
        vlm,
        policy,
        policy_json: json,
        outliers: None,
    })
}

/// `name`'s layer structure (vision depth and DeepStack taps, LM layers, adapter blocks, DiT
/// blocks and flow steps) at `tiny`'s widths. A control step of the twin records the same
/// dispatches as one of the preset, so tests can count a `full` step's dispatches without
/// synthesizing gigabytes of weights.
pub fn structure_twin(name: &str) -> Result<Preset> {
    let big = preset(name)?;
    let tiny = preset("tiny")?;
    let mut vlm = tiny.vlm.clone();
    vlm.vision.depth = big.vlm.vision.depth;
    vlm.vision.deepstack_visual_indexes = big.vlm.vision.deepstack_visual_indexes.clone();
    vlm.text.num_hidden_layers = big.vlm.text.num_hidden_layers;
    let (a, h) = (&tiny.policy.world_adapter, &tiny.policy.action_head);
    let json = policy_json(
        [a.num_queries, big.policy.world_adapter.num_layers, a.hidden_size, a.num_heads, a.ffn_size],
        [
            h.hidden_size,
            h.num_heads,
            big.policy.action_head.num_layers,
            h.output_dim,
            h.mlp_hidden_size,
            h.num_future_tokens,
            h.max_seq_len,
        ],
        big.policy.action_head.state_dim,
    );
    let policy = PolicyConfig::parse(&json)?;
    Ok(Preset {
        name: big.name,
        about: "a preset's layer structure at tiny widths",
        vlm,
        policy,
        policy_json: json,
        outliers: None,
    })
}

/// Synthetic min/max statistics for the 7-D actions (gripper not normalized).
const STATISTICS: &str = r#"{
  "synthetic": {
    "action": {
      "min": [-0.9375, -0.9375, -0.9375, -0.375, -0.375, -0.375, -1.0],
      "max": [0.9375, 0.9375, 0.9375, 0.375, 0.375, 0.375, 1.0],
      "mask": [true, true, true, true, true, true, false]
    },
    "worldtokens": "synthetic statistics of a random-weight preset"
  }
}
"#;

/// Every tensor of the policy file (`world_adapter.*` then `action_model.*`).
pub fn policy_manifest(vlm: &Qwen3VlConfig, policy: &PolicyConfig) -> Result<Vec<WeightSpec>> {
    use worldtokens_loader::Architecture;
    let (mut m, encoder) = match policy.architecture {
        Architecture::WorldTokens => {
            (world_adapter::manifest(&policy.world_adapter, vlm.text.hidden_size)?, policy.world_adapter.hidden_size)
        }
        Architecture::QwenGr00t => (Vec::new(), vlm.text.hidden_size),
    };
    m.extend(action_expert::manifest(&policy.action_head, encoder)?);
    Ok(m)
}

/// Every tensor of a package: the VLM's, then the policy file's.
pub fn package_manifest(vlm: &Qwen3VlConfig, policy: &PolicyConfig) -> Result<Vec<WeightSpec>> {
    let mut m = manifest(vlm)?;
    m.extend(policy_manifest(vlm, policy)?);
    Ok(m)
}

/// Bytes the synthesized package's two weight files take in `dtype`.
pub fn package_bytes(p: &Preset, dtype: StoreDtype) -> Result<usize> {
    Ok(package_manifest(&p.vlm, &p.policy)?.iter().map(WeightSpec::elements).sum::<usize>() * dtype.bytes())
}

/// The start of the name of the temp folder `synth_package` writes `name` in (the process id and
/// a timestamp follow), for tools that clear what interrupted runs left behind.
pub fn partial_prefix(name: &std::ffi::OsStr) -> String {
    format!(".{}.partial-", name.to_string_lossy())
}

/// Write the preset as a source package into `dir`, which must not exist yet. Everything goes to
/// a hidden temp folder beside it first and is renamed at the end, so a failed run leaves no
/// package behind. `progress(done, total)` is called in bytes as the weights are written.
pub fn synth_package(
    p: &Preset,
    dir: &Path,
    seed: u64,
    dtype: StoreDtype,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<()> {
    let io = |what: &Path, e: std::io::Error| ModelError::Input(format!("cannot write {}: {e}", what.display()));
    if dir.exists() {
        return Err(ModelError::Input(format!(
            "{} already exists; choose a new --out folder (synth never overwrites)",
            dir.display()
        )));
    }
    // A temp folder beside the target, unique to this process and this moment (so concurrent
    // first uses of the built-in policy do not collide, a folder an interrupted run left behind
    // never blocks a later one whose process id repeats it, as in containers, and no folder of
    // the user's is ever reused or deleted).
    let name = dir.file_name().ok_or_else(|| ModelError::Input(format!("--out {} names no folder", dir.display())))?;
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let tmp = parent.join(format!("{}{}-{nanos}", partial_prefix(name), std::process::id()));
    std::fs::create_dir(&tmp).map_err(|e| io(&tmp, e))?;
    let result = (|| -> Result<()> {
        let write = |name: &str, text: &str| std::fs::write(tmp.join(name), text).map_err(|e| io(&tmp.join(name), e));
        write("config.json", &p.vlm.to_json())?;
        write("tokenizer.json", TOKENIZER)?;
        write("policy_config.json", &p.policy_json)?;
        write("dataset_statistics.json", STATISTICS)?;
        write(
            "README.md",
            &format!(
                "# worldtokens `{}` preset (random weights)\n\n{}.\n\nWritten by `worldtokens synth --preset {} --seed {seed}`. \
                 The weights are random: nothing this policy outputs means anything. It exists to benchmark \
                 and test the engine without downloading a checkpoint.\n",
                p.name, p.about, p.name
            ),
        )?;
        let total = package_bytes(p, dtype)?;
        let mut done = 0;
        let mut step = |n: usize| {
            done += n;
            progress(done, total);
        };
        let (vm, pm) = (manifest(&p.vlm)?, policy_manifest(&p.vlm, &p.policy)?);
        random_checkpoint_with(&tmp.join("model.safetensors"), &vm, dtype, seed, p.outliers, &mut step)?;
        random_checkpoint_with(&tmp.join("policy.safetensors"), &pm, dtype, seed ^ 0x5eed, p.outliers, &mut step)?;
        Ok(())
    })();
    let result = result.and_then(|()| std::fs::rename(&tmp, dir).map_err(|e| io(dir, e)));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}
