//! `worldtokens act`: one control step of a World Tokens policy package on camera views, an
//! instruction and optionally a state; prints the action chunk.

use crate::encode::{dump, Data};
use crate::json::{self, Fields};
use clap::Args;
use std::path::PathBuf;
use worldtokens_engine::{DeviceOptions, Engine};
use worldtokens_loader::{Package, Rgb8};
use worldtokens_models::policy::{CompileOptions, Observation, Policy};

#[derive(Args)]
pub struct ActArgs {
    /// A policy package folder or a converted file (default: the built-in `small` random-weight
    /// policy, synthesized into the cache on first use)
    #[arg(long)]
    model: Option<PathBuf>,
    /// A camera view (PNG or JPEG), one per camera in the package's camera order (default with the
    /// built-in policy: two bundled sample photos)
    #[arg(long = "image")]
    images: Vec<PathBuf>,
    /// The instruction
    #[arg(long, default_value = crate::builtin::INSTRUCTION)]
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
    /// Storage dtype of the weight matrices on the GPU: bf16, f16 or f32 (default: the converted
    /// file's, else bf16)
    #[arg(long)]
    dtype: Option<String>,
    /// Longest instruction (in tokens) the compiled step accepts
    #[arg(long, default_value_t = 64)]
    max_instruction_tokens: usize,
    /// Write the intermediate results to this safetensors file: vision.pixel_values, vlm.input_ids,
    /// vlm.features, adapter.world_tokens (world_tokens only), actions.normalized, actions
    #[arg(long)]
    dump: Option<PathBuf>,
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
    let state: Option<Vec<f32>> = match &a.state {
        Some(s) => Some(
            s.split(',')
                .map(|v| v.trim().parse::<f32>().map_err(|_| format!("--state: `{v}` is not a number")))
                .collect::<Result<_, _>>()?,
        ),
        None => None,
    };
    let noise = a.noise.as_ref().map(read_noise).transpose()?;
    let builtin = a.model.is_none();
    let images: Vec<Rgb8> = match (a.images.is_empty(), builtin) {
        (true, true) => crate::builtin::sample_views(),
        (true, false) => {
            return Err("give one --image per camera of the policy (see `worldtokens inspect MODEL`)".into())
        }
        (false, _) => a.images.iter().map(|p| Rgb8::open(p).map_err(|e| err(&e))).collect::<Result<_, _>>()?,
    };
    let path = match &a.model {
        Some(m) => m.clone(),
        None => crate::builtin::preset_package("small")?,
    };
    if let Some(d) = &a.dump {
        if d.exists() {
            return Err(format!("--dump {} already exists; act never overwrites", d.display()));
        }
    }
    let e = Engine::new(opts).map_err(|e| err(&e))?;
    let package = Package::open(&path).map_err(|e| err(&e))?;
    package.notes.iter().for_each(|n| eprintln!("note: {n}"));
    let dtype = Policy::runtime_dtype(&package, a.dtype.as_deref()).map_err(|e| err(&e))?;
    let policy = Policy::from_package(&e, package, dtype).map_err(|e| err(&e))?;
    let sizes: Vec<(usize, usize)> = images.iter().map(|i| (i.width, i.height)).collect();
    let copts = CompileOptions {
        max_instruction_tokens: a.max_instruction_tokens,
        with_state: state.is_some(),
        seed: a.seed,
        capture: a.dump.is_some(),
        ..CompileOptions::new(&sizes)
    };
    let mut compiled = policy.compile(&e, &copts).map_err(|e| err(&e))?;
    let obs =
        Observation { images: &images, instruction: &a.instruction, state: state.as_deref(), noise: noise.as_deref() };
    let chunk = compiled.act(&e, &obs).map_err(|e| err(&e))?;
    if let (Some(path), Some(c)) = (&a.dump, &chunk.capture) {
        let ids: Vec<i64> = c.input_ids.iter().map(|&i| i as i64).collect();
        let hw = vec![chunk.horizon, chunk.action_dim];
        let mut tensors = vec![
            ("vision.pixel_values", Data::F32(&c.pixel_values), c.pixel_shape.to_vec()),
            ("vlm.input_ids", Data::I64(&ids), vec![ids.len()]),
            ("vlm.features", Data::F32(&c.features), c.feature_shape.to_vec()),
            ("actions.normalized", Data::F32(&chunk.normalized), hw.clone()),
            ("actions", Data::F32(&chunk.actions), hw),
        ];
        if let Some((w, shape)) = &c.world_tokens {
            tensors.push(("adapter.world_tokens", Data::F32(w), shape.to_vec()));
        }
        dump(path, &tensors)?;
    }
    if builtin && !a.json {
        let views = if a.images.is_empty() { " with the bundled sample views" } else { "" };
        println!("policy: the built-in `small` preset (RANDOM weights: the actions mean nothing){views}");
    }
    let rows: Vec<&[f32]> = chunk.actions.chunks(chunk.action_dim).collect();
    if a.json {
        #[derive(serde::Serialize)]
        struct Out<'a> {
            actions: &'a [&'a [f32]],
            timing_ms: Fields<&'a str, f64>,
        }
        let mut timing = vec![("total", chunk.total_ms)];
        timing.extend(chunk.gpu_ms.iter().map(|(n, v)| (n.as_str(), *v)));
        json::print(&Out { actions: &rows, timing_ms: Fields(timing) })?;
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
