//! `worldtokens act`: one control step of a World Tokens policy package on camera views, an
//! instruction and optionally a state; prints the action chunk.

use crate::json::Value;
use clap::Args;
use std::path::PathBuf;
use worldtokens_engine::{DType, DeviceOptions, Engine};
use worldtokens_loader::Rgb8;
use worldtokens_models::policy::{Observation, Policy};

#[derive(Args)]
pub struct ActArgs {
    /// Policy package folder (Qwen3-VL files + policy_config.json + policy.safetensors)
    #[arg(long)]
    model: PathBuf,
    /// A camera view (PNG or JPEG), one per camera in the package's camera order
    #[arg(long = "image", required = true)]
    images: Vec<PathBuf>,
    /// The instruction
    #[arg(long)]
    instruction: String,
    /// Robot state, comma-separated (e.g. "-0.1,0.2,…")
    #[arg(long, allow_hyphen_values = true)]
    state: Option<String>,
    /// A safetensors file whose tensor `noise` (H × A, f32) replaces the seeded initial noise
    #[arg(long)]
    noise: Option<PathBuf>,
    /// Seed of the initial noise when --noise is not given
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weight matrices on the GPU: bf16, f16 or f32
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Longest instruction (in tokens) the compiled step accepts
    #[arg(long, default_value_t = 64)]
    max_instruction_tokens: usize,
    /// Print {"actions": [[…]…], "timing_ms": {…}} instead of text
    #[arg(long)]
    json: bool,
}

fn read_noise(path: &PathBuf) -> Result<Vec<f32>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| format!("{}: not a safetensors file ({e:?})", path.display()))?;
    let t = st.tensor("noise").map_err(|_| format!("{} has no tensor `noise`", path.display()))?;
    if t.dtype() != safetensors::Dtype::F32 {
        return Err(format!("{}: `noise` must be f32, is {:?}", path.display(), t.dtype()));
    }
    Ok(t.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

pub fn run(opts: &DeviceOptions, a: &ActArgs) -> Result<(), String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let dtype = DType::parse(&a.dtype).map_err(|e| err(&e))?;
    let state: Option<Vec<f32>> = match &a.state {
        Some(s) => Some(
            s.split(',')
                .map(|v| v.trim().parse::<f32>().map_err(|_| format!("--state: `{v}` is not a number")))
                .collect::<Result<_, _>>()?,
        ),
        None => None,
    };
    let noise = a.noise.as_ref().map(read_noise).transpose()?;
    let images: Vec<Rgb8> = a.images.iter().map(|p| Rgb8::open(p).map_err(|e| err(&e))).collect::<Result<_, _>>()?;
    let e = Engine::new(opts).map_err(|e| err(&e))?;
    let policy = Policy::load(&e, &a.model, dtype).map_err(|e| err(&e))?;
    let sizes: Vec<(usize, usize)> = images.iter().map(|i| (i.width, i.height)).collect();
    let mut compiled =
        policy.compile(&e, &sizes, a.max_instruction_tokens, state.is_some(), a.seed).map_err(|e| err(&e))?;
    let obs =
        Observation { images: &images, instruction: &a.instruction, state: state.as_deref(), noise: noise.as_deref() };
    let chunk = compiled.act(&e, &obs).map_err(|e| err(&e))?;
    let rows: Vec<&[f32]> = chunk.actions.chunks(chunk.action_dim).collect();
    if a.json {
        let actions =
            Value::Arr(rows.iter().map(|r| Value::Arr(r.iter().map(|&v| Value::Num(v as f64)).collect())).collect());
        let mut timing = vec![("total", Value::Num(chunk.total_ms))];
        timing.extend(chunk.gpu_ms.iter().map(|(n, v)| (n.as_str(), Value::Num(*v))));
        println!("{}", Value::obj(vec![("actions", actions), ("timing_ms", Value::obj(timing))]).render());
    } else {
        println!("adapter: {}", e.gpu.describe());
        println!("{} actions × {} dims (weights {}):", chunk.horizon, chunk.action_dim, dtype.name());
        for r in rows {
            let cells: Vec<String> = r.iter().map(|v| format!("{v:>9.4}")).collect();
            println!("  {}", cells.join(" "));
        }
        let parts: Vec<String> = chunk.gpu_ms.iter().map(|(n, v)| format!("{n} {v:.1} ms")).collect();
        println!(
            "step: {:.1} ms{}",
            chunk.total_ms,
            if parts.is_empty() { String::new() } else { format!(" (GPU: {})", parts.join(", ")) }
        );
    }
    Ok(())
}
