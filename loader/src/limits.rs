//! The engine's stated limits on sizes that come from outside: every size read from a file
//! (configs, statistics, checkpoints, pickles, images) or given on the command line is checked
//! against one of these before anything is allocated from it, so a corrupt or hostile file gets an
//! error that names the limit instead of an abort trying to allocate terabytes or a run that never
//! ends. Each limit is far above the deployed policy (docs/REFERENCE.md §2, §7, §8) and above the
//! largest public checkpoints of the same families; docs/RELIABILITY.md has the table.

use crate::error::{LoadError, Result};

/// Layers of any stack: vision blocks, language-model layers, adapter blocks, DiT blocks
/// (deployed: 24, 28, 12, 16).
pub const MAX_LAYERS: usize = 512;
/// Any width: hidden, intermediate and FFN sizes, the head's output and MLP sizes (deployed at
/// most 6144; the largest Qwen3 has 25600).
pub const MAX_WIDTH: usize = 1 << 17;
/// Attention heads of any attention (deployed at most 16).
pub const MAX_HEADS: usize = 1024;
/// The width of one attention head (deployed: 64 and 128; the attention kernel takes ≤ 256).
pub const MAX_HEAD_DIM: usize = 1024;
/// Vocabulary rows of the token table (deployed: 151,936).
pub const MAX_VOCAB: usize = 1 << 21;
/// Patch side in pixels (deployed: 16).
pub const MAX_PATCH_SIZE: usize = 64;
/// The patch merge factor and the temporal patch size (deployed: 2 and 2).
pub const MAX_MERGE_SIZE: usize = 8;
/// Rows of the vision position table (deployed: 2304 = 48²).
pub const MAX_POSITION_EMBEDDINGS: usize = 1 << 20;
/// Width and height of any image: decoded files, the policy's `image_size`, `bench --image-size`.
pub const MAX_IMAGE_SIDE: usize = 16384;
/// Pixels of one image the processor may be asked to make (`min_pixels`, `max_pixels`,
/// `image_size`, `bench --image-size`): 4096², Qwen3-VL's own `longest_edge`.
pub const MAX_IMAGE_PIXELS: usize = 1 << 24;
/// Bytes a decoded image (and a JPEG decoder's planes) may take: 1 GiB.
pub const MAX_DECODED_IMAGE_BYTES: u64 = 1 << 30;
/// Tokens of a learned sequence: adapter queries, future tokens, the DiT's `max_seq_len`
/// (deployed: 256, 32, 1024).
pub const MAX_TOKENS: usize = 1 << 16;
/// The longest instruction a control step can be compiled for (`--max-instruction-tokens`).
pub const MAX_INSTRUCTION_TOKENS: usize = 8192;
/// Action and state dimensions (deployed: 7 and 0–7).
pub const MAX_ACTION_DIM: usize = 4096;
/// Actions per chunk (deployed: 8).
pub const MAX_HORIZON: usize = 4096;
/// Euler steps of the flow (deployed: 4); more than the 1000 timestep buckets cannot differ.
pub const MAX_FLOW_STEPS: usize = 1000;
/// Cameras of a policy, and `bench --views`.
pub const MAX_CAMERAS: usize = 64;
/// Observations one compiled step takes at once (`CompileOptions::batch`).
pub const MAX_BATCH: usize = 256;
/// Timed or warm-up iterations of `bench`.
pub const MAX_BENCH_ITERS: usize = 1_000_000;
/// A package's text files (configs, tokenizer, statistics): Qwen's tokenizer.json is 11 MB.
pub const MAX_TEXT_FILE_BYTES: u64 = 256 << 20;
/// An image file (PNG or JPEG) given to `act` or `encode`.
pub const MAX_IMAGE_FILE_BYTES: u64 = 1 << 30;
/// A `--noise` file (H × A f32 values and a header).
pub const MAX_NOISE_FILE_BYTES: u64 = 64 << 20;
/// Shard files a `model.safetensors.index.json` may name.
pub const MAX_SHARDS: usize = 4096;
/// Scans of a progressive JPEG: libjpeg-turbo has no default limit (`TJPARAM_SCANLIMIT` is 0)
/// but its own fuzzers set 500; a complete encoder script uses about 10.
pub const MAX_JPEG_SCANS: usize = 500;
/// Block decodes of all scans together, per 8×8 block of the frame: bounds the work of a small
/// file whose many scans each sweep a large frame with end-of-band runs (libjpeg's standard
/// progression costs about 6 per block and component).
pub const MAX_JPEG_BLOCK_VISITS_PER_BLOCK: u64 = 100;
/// Opcodes a `.pt` pickle may execute (real state dicts: about 10 per tensor).
pub const MAX_PICKLE_OPS: usize = 64 << 20;
/// Bytes of strings and names a `.pt` pickle may make the reader materialize, counting every copy
/// (a name shared through the memo and reached many times over is counted each time).
pub const MAX_PICKLE_MATERIALIZED_BYTES: usize = 512 << 20;

/// `value` must be in `min..=max`; `what` names the field (`"policy_config.json: world_adapter.num_layers"`).
pub fn check(what: &str, value: usize, min: usize, max: usize) -> Result<()> {
    if value < min {
        let need = if min == 1 { "positive".to_string() } else { format!("at least {min}") };
        return Err(LoadError::Config(format!("{what} is {value}; it must be {need}")));
    }
    if value > max {
        return Err(LoadError::Config(format!(
            "{what} is {value}, over this engine's limit of {max} (docs/RELIABILITY.md lists the limits); \
             the file is likely corrupt or not meant for this engine"
        )));
    }
    Ok(())
}

/// An image size (`[W, H]` or W×H) against [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_PIXELS`].
pub fn check_image_size(what: &str, width: usize, height: usize) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(LoadError::Config(format!("{what} {width}×{height} is empty; both sides must be positive")));
    }
    let side = width.max(height);
    if side > MAX_IMAGE_SIDE || width.saturating_mul(height) > MAX_IMAGE_PIXELS {
        return Err(LoadError::Config(format!(
            "{what} {width}×{height} is over this engine's limits of {MAX_IMAGE_SIDE} pixels a side and \
             {MAX_IMAGE_PIXELS} pixels in all (4096×4096); use a smaller size"
        )));
    }
    Ok(())
}
