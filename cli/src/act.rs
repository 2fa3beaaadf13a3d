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
    /// Robot state, comma-separated (e.g. "-0.1,0.2,…"); required when the policy has a state
    /// encoder (action_head.state_dim > 0), unless --no-state
    #[arg(long, allow_hyphen_values = true, conflicts_with = "no_state")]
    state: Option<String>,
    /// Run a policy that has a state encoder without its state token (only meaningful if it was
    /// trained to work without one; otherwise its actions are plausible but wrong)
    #[arg(long)]
    no_state: bool,
    /// A safetensors file whose tensor `noise` (shape [H, A] or [1, H, A], f32) replaces the seeded
    /// initial noise
    #[arg(long)]
    noise: Option<PathBuf>,
    /// Seed of the initial noise when --noise is not given
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weight matrices on the GPU: bf16, f16 or f32 (default: the converted
    /// file's, else bf16)
    #[arg(long)]
    dtype: Option<String>,
    /// Longest instruction (in tokens) the compiled step accepts (at most 8192)
    #[arg(long, default_value_t = 64, value_parser = crate::flags::at_most(worldtokens_loader::limits::MAX_INSTRUCTION_TOKENS))]
    max_instruction_tokens: usize,
    /// Write the intermediate results to this safetensors file: vision.pixel_values, vlm.input_ids,
    /// vlm.features, adapter.world_tokens (world_tokens only), actions.normalized, actions
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Print {"actions": [[…]…], "timing_ms": {…}} instead of text
    #[arg(long)]
    json: bool,
}

/// The `noise` tensor of a safetensors file (f32), with its shape; the file is read capped.
fn read_noise(path: &std::path::Path) -> Result<(Vec<f32>, Vec<usize>), String> {
    use worldtokens_loader::{files, limits};
    let bytes = files::read_capped(path, limits::MAX_NOISE_FILE_BYTES)
        .map_err(|e| format!("cannot read {}: {e} (--noise)", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| format!("{}: not a safetensors file ({e:?})", path.display()))?;
    let t = st.tensor("noise").map_err(|_| format!("{} has no tensor `noise`", path.display()))?;
    if t.dtype() != safetensors::Dtype::F32 {
        return Err(format!("{}: `noise` must be f32, is {:?}", path.display(), t.dtype()));
    }
    let values = t.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok((values, t.shape().to_vec()))
}

/// The noise must have the chunk's shape exactly: [H, A] (or [1, H, A]). A transposed [A, H]
/// tensor has the same number of values and would silently be read in the wrong order.
fn check_noise_shape(path: &std::path::Path, shape: &[usize], horizon: usize, dim: usize) -> Result<(), String> {
    if shape == [horizon, dim] || shape == [1, horizon, dim] {
        return Ok(());
    }
    let hint = if shape == [dim, horizon] { " (it looks transposed)" } else { "" };
    Err(format!(
        "--noise {}: tensor `noise` has shape {shape:?} but the policy's chunk is [{horizon}, {dim}] \
         (action_horizon × action_dim; [1, {horizon}, {dim}] is accepted too){hint}",
        path.display()
    ))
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
    let noise_file = a.noise.as_deref().map(read_noise).transpose()?;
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
        if std::fs::symlink_metadata(d).is_ok() {
            return Err(format!("--dump {} already exists; act never overwrites", d.display()));
        }
    }
    let e = Engine::new(opts).map_err(|e| err(&e))?;
    let package = Package::open(&path).map_err(|e| err(&e))?;
    package.notes.iter().for_each(|n| eprintln!("note: {n}"));
    let dtype = Policy::runtime_dtype(&package, a.dtype.as_deref()).map_err(|e| err(&e))?;
    let head = &package.policy.action_head;
    if let (Some((_, shape)), Some(path)) = (&noise_file, &a.noise) {
        check_noise_shape(path, shape, head.action_horizon, head.action_dim)?;
    }
    let noise = noise_file.map(|(values, _)| values);
    if state.is_some() && head.state_dim == 0 {
        return Err("--state given but the policy has no state encoder (action_head.state_dim = 0)".into());
    }
    // A policy with a state encoder run without its state gives plausible but wrong actions: the
    // step is compiled with the state unless --no-state says otherwise, and a missing --state is
    // an error below (the built-in random policy takes a zero state).
    let with_state = state.is_some() || (head.state_dim > 0 && !a.no_state);
    let state_dim = head.state_dim;
    let policy = Policy::from_package(&e, package, dtype).map_err(|e| err(&e))?;
    let sizes: Vec<(usize, usize)> = images.iter().map(|i| (i.width, i.height)).collect();
    let copts = CompileOptions {
        max_instruction_tokens: a.max_instruction_tokens,
        with_state,
        seed: a.seed,
        capture: a.dump.is_some(),
        ..CompileOptions::new(&sizes)
    };
    let mut compiled = policy.compile(&e, &copts).map_err(|e| err(&e))?;
    let state = match state {
        None if with_state && builtin => {
            eprintln!("note: the built-in policy's {state_dim}-D state is all zeros (give --state to set it)");
            Some(vec![0.0; state_dim])
        }
        None if with_state => {
            return Err(format!(
                "the policy has a {state_dim}-D state encoder (policy_config.json action_head.state_dim); give \
                 --state with {state_dim} comma-separated values, or --no-state to run it without its state \
                 token (only meaningful if it was trained that way)"
            ))
        }
        s => s,
    };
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
