//! `worldtokens synth`: a random-weight policy package in the real layout and key names.

use crate::progress::{Progress, Unit};
use clap::Args;
use std::path::PathBuf;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::tools::presets::{package_bytes, preset, synth_package};
use worldtokens_models::tools::synth::Outliers;

#[derive(Args)]
pub struct SynthArgs {
    /// Geometry: full (the paper's: Qwen3-VL-2B, 256×2048×12 adapter, DiT-B), small or tiny
    #[arg(long)]
    preset: String,
    /// Folder to create (must not exist)
    #[arg(long)]
    out: PathBuf,
    /// Seed of the random weights
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Dtype of the weight files: bf16 (as Hugging Face ships Qwen3-VL), f16 or f32
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Heavy-tailed weights: 0.5% of every matrix's input channels ×20, as trained LLMs' outlier
    /// channels are (to measure quantization on weights that are not flatteringly uniform)
    #[arg(long)]
    outliers: bool,
}

pub fn parse_store_dtype(s: &str) -> Result<StoreDtype, String> {
    match s.to_ascii_lowercase().as_str() {
        "bf16" | "bfloat16" => Ok(StoreDtype::BF16),
        "f16" | "fp16" | "float16" => Ok(StoreDtype::F16),
        "f32" | "fp32" | "float32" => Ok(StoreDtype::F32),
        _ => Err(format!("unknown dtype `{s}`; use bf16, f16 or f32")),
    }
}

pub fn run(a: &SynthArgs) -> Result<(), String> {
    let dtype = parse_store_dtype(&a.dtype)?;
    let mut p = preset(&a.preset).map_err(|e| e.to_string())?;
    p.outliers = a.outliers.then_some(Outliers::LLM_LIKE);
    let total = package_bytes(&p, dtype).map_err(|e| e.to_string())?;
    eprintln!(
        "writing the `{}` preset ({}) with RANDOM weights, seed {}: {:.1} MB",
        p.name,
        p.about,
        a.seed,
        total as f64 / 1e6
    );
    let mut bar = Progress::new("synth", total, Unit::Bytes);
    synth_package(&p, &a.out, a.seed, dtype, &mut |d, _| bar.set(d)).map_err(|e| e.to_string())?;
    println!("wrote {} (random weights: nothing it computes means anything)", a.out.display());
    Ok(())
}
