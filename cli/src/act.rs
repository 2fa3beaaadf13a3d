//! `worldtokens act`: one control step of a World Tokens policy package on camera views, an
//! instruction and optionally a state; prints the action chunk.

use crate::encode::{dump, Data};
use crate::json::{self, Fields};
use clap::Args;
use std::path::{Path, PathBuf};
use worldtokens_engine::DeviceOptions;
use worldtokens_loader::Rgb8;
use worldtokens_runtime::{Error, Field, Noise, Options, Prefix, Request, Schedule, Session, State, Steps};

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
    /// file's, else bf16); or int8, int4, int4-g64, int4-g32 to quantize them while loading (as
    /// `convert --quantize` would; a quantized file keeps its own format)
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
    /// A JSON list of observations, run as batches (those of one view geometry in one step):
    /// [{"images": ["a.png", "b.png"], "instruction": "…", "state": [..], "seed": 0, "noise":
    /// "n.safetensors"}, …], paths relative to the file; prints one chunk per observation in
    /// order (`--json`: a list of {"actions", "timing_ms"} or {"error"})
    #[arg(long, conflicts_with_all = ["images", "state", "no_state", "noise", "dump", "prev_actions"])]
    batch_file: Option<PathBuf>,
    /// Real-time chunking: a safetensors file whose tensor `actions` (shape [K, A], f32, robot
    /// units) is what the previous chunk planned for this chunk's first K rows; the chunk is
    /// guided towards it (docs/CLI.md, "Real-time chunking")
    #[arg(long)]
    prev_actions: Option<PathBuf>,
    /// With --prev-actions: the actions that execute before this chunk arrives (d)
    #[arg(long, default_value_t = 0, requires = "prev_actions", value_parser = crate::flags::at_most(worldtokens_loader::limits::MAX_HORIZON))]
    inference_delay: usize,
    /// With --prev-actions: rows from this one on are not guided (P; default: every row given)
    #[arg(long, requires = "prev_actions", value_parser = crate::flags::at_most(worldtokens_loader::limits::MAX_HORIZON))]
    prefix_horizon: Option<usize>,
    /// With --prev-actions: how the guidance weight falls from d to P: exp, linear, ones or zeros
    #[arg(long, default_value = "exp", requires = "prev_actions", value_parser = parse_schedule)]
    prefix_schedule: Schedule,
    /// With --prev-actions: the largest guidance weight β
    #[arg(long, default_value_t = 5.0, requires = "prev_actions", allow_negative_numbers = true)]
    max_guidance: f32,
}

fn parse_schedule(s: &str) -> Result<Schedule, String> {
    Schedule::parse(s).map_err(|e| e.to_string())
}

/// The `actions` tensor of a `--prev-actions` file (f32), as given (checked with the request).
fn read_prev_actions(path: &Path) -> Result<(Vec<f32>, Vec<usize>), String> {
    use worldtokens_loader::{files, limits};
    let bytes = files::read_capped(path, limits::MAX_NOISE_FILE_BYTES)
        .map_err(|e| format!("cannot read {}: {e} (--prev-actions)", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| format!("--prev-actions {}: not a safetensors file ({e:?})", path.display()))?;
    let t = st.tensor("actions").map_err(|_| format!("--prev-actions {} has no tensor `actions`", path.display()))?;
    if t.dtype() != safetensors::Dtype::F32 {
        return Err(format!("--prev-actions {}: `actions` must be f32, is {:?}", path.display(), t.dtype()));
    }
    let values = t.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    Ok((values, t.shape().to_vec()))
}

/// One observation of a `--batch-file`.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct BatchRow {
    images: Vec<PathBuf>,
    instruction: String,
    #[serde(default)]
    state: Option<Vec<f32>>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    noise: Option<PathBuf>,
}

/// The observations of a `--batch-file` as requests (seed 0 when a row gives neither noise nor
/// a seed, as `act`'s own --seed default).
fn batch_requests(path: &Path) -> Result<Vec<Request>, String> {
    use worldtokens_loader::{files, limits};
    let text = files::read_text(path, limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| format!("cannot read {}: {e} (--batch-file)", path.display()))?;
    let rows: Vec<BatchRow> = serde_json::from_str(&text)
        .map_err(|e| format!("--batch-file {}: not a JSON list of observations ({e})", path.display()))?;
    if rows.is_empty() || rows.len() > limits::MAX_BATCH * 64 {
        return Err(format!(
            "--batch-file {}: {} observations (give 1 to {})",
            path.display(),
            rows.len(),
            limits::MAX_BATCH * 64
        ));
    }
    let dir = path.parent().unwrap_or(Path::new("."));
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| {
            let images = r
                .images
                .iter()
                .map(|p| Rgb8::open(&dir.join(p)).map_err(|e| format!("observation {i}: {e}")))
                .collect::<Result<_, _>>()?;
            let noise =
                r.noise.map(|p| read_noise(&dir.join(p))).transpose().map_err(|e| format!("observation {i}: {e}"))?;
            Ok(Request {
                state: r.state.map_or(State::Absent, State::Given),
                seed: Some(r.seed.unwrap_or(0)),
                noise,
                ..Request::new(images, r.instruction)
            })
        })
        .collect()
}

/// `act --batch-file`: every observation answered in order; the exit status fails when any did.
fn run_batch(opts: &DeviceOptions, a: &ActArgs, path: &Path) -> Result<(), String> {
    let requests = batch_requests(path)?;
    let model = match &a.model {
        Some(m) => m.clone(),
        None => crate::builtin::preset_package("small")?,
    };
    let session = Session::open(&Options {
        dtype: a.dtype.clone(),
        max_instruction_tokens: a.max_instruction_tokens,
        ..Options::new(opts.clone(), model)
    })
    .map_err(|e| e.to_string())?;
    let answers = Steps::new(&session).act_batch(&requests);
    let failed = answers.iter().filter(|r| r.is_err()).count();
    if a.json {
        let out: Vec<serde_json::Value> = answers
            .iter()
            .map(|r| match r {
                Ok(reply) => {
                    let c = &reply.chunk;
                    let mut timing = serde_json::Map::new();
                    timing.insert("total".into(), c.total_ms.into());
                    for (name, ms) in &c.gpu_ms {
                        timing.insert(name.clone(), (*ms).into());
                    }
                    let rows: Vec<&[f32]> = c.actions.chunks(c.action_dim).collect();
                    serde_json::json!({ "actions": rows, "timing_ms": timing })
                }
                Err(e) => serde_json::json!({ "error": e.to_string() }),
            })
            .collect();
        json::print(&out)?;
    } else {
        for (i, r) in answers.iter().enumerate() {
            match r {
                Ok(reply) => {
                    let c = &reply.chunk;
                    println!(
                        "observation {i}: {} actions × {} dims, step {:.1} ms",
                        c.horizon, c.action_dim, c.total_ms
                    );
                    for row in c.actions.chunks(c.action_dim) {
                        let cells: Vec<String> = row.iter().map(|v| format!("{v:>9.4}")).collect();
                        println!("  {}", cells.join(" "));
                    }
                }
                Err(e) => println!("observation {i}: error: {e}"),
            }
        }
    }
    match failed {
        0 => Ok(()),
        n => Err(format!("{n} of {} observations failed (their errors are printed in their place)", answers.len())),
    }
}

/// The `noise` tensor of a safetensors file (f32) as given (its shape is checked with the rest of
/// the request); the file is read capped.
fn read_noise(path: &std::path::Path) -> Result<Noise, String> {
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
    Ok(Noise { values, shape: t.shape().to_vec() })
}

/// A request's problem in this command's words: the flag that carries the field first.
fn flagged(e: Error, a: &ActArgs) -> String {
    let Error::Invalid(i) = &e else { return e.to_string() };
    match i.field {
        Field::Images => format!("--image: {}", i.problem),
        Field::Instruction => format!("--instruction: {}", i.problem),
        Field::Noise => format!("--noise {}: {}", a.noise.as_deref().unwrap_or(Path::new("")).display(), i.problem),
        Field::UnnormKey => i.problem.clone(),
        Field::Prefix => format!("--prev-actions: {}", i.problem),
        Field::PrefixHorizon => format!("--prefix-horizon: {}", i.problem),
        Field::MaxGuidance => format!("--max-guidance: {}", i.problem),
        Field::State if a.state.is_some() => format!("--state: {}", i.problem),
        Field::State => format!(
            "{}; give --state with comma-separated values, or --no-state to run it without its state token \
             (only meaningful if it was trained that way)",
            i.problem
        ),
    }
}

pub fn run(opts: &DeviceOptions, a: &ActArgs) -> Result<(), String> {
    if let Some(path) = &a.batch_file {
        return run_batch(opts, a, path);
    }
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let given: Option<Vec<f32>> = match &a.state {
        Some(s) => Some(
            s.split(',')
                .map(|v| v.trim().parse::<f32>().map_err(|_| format!("--state: `{v}` is not a number")))
                .collect::<Result<_, _>>()?,
        ),
        None => None,
    };
    let noise = a.noise.as_deref().map(read_noise).transpose()?;
    let prefix = match &a.prev_actions {
        Some(path) => {
            let (actions, shape) = read_prev_actions(path)?;
            Some(Prefix {
                delay: a.inference_delay,
                horizon: a.prefix_horizon,
                schedule: a.prefix_schedule,
                max_guidance: a.max_guidance,
                ..Prefix::new(actions, shape)
            })
        }
        None => None,
    };
    let builtin = a.model.is_none();
    let images: Vec<Rgb8> = match (a.images.is_empty(), builtin) {
        (true, true) => crate::builtin::sample_views(),
        (true, false) => {
            return Err("give one --image per camera of the policy (see `worldtokens inspect MODEL`)".into())
        }
        (false, _) => a.images.iter().map(|p| Rgb8::open(p).map_err(|e| err(&e))).collect::<Result<_, _>>()?,
    };
    let model = match &a.model {
        Some(m) => m.clone(),
        None => crate::builtin::preset_package("small")?,
    };
    if let Some(d) = &a.dump {
        if std::fs::symlink_metadata(d).is_ok() {
            return Err(format!("--dump {} already exists; act never overwrites", d.display()));
        }
    }
    let session = Session::open(&Options {
        dtype: a.dtype.clone(),
        max_instruction_tokens: a.max_instruction_tokens,
        ..Options::new(opts.clone(), model)
    })
    .map_err(|e| err(&e))?;
    let state_dim = session.metadata.state_dim;
    // A policy with a state encoder run without its state gives plausible but wrong actions: a
    // missing --state is an error unless --no-state says otherwise (the built-in random policy
    // takes a zero state).
    let state = match given {
        Some(v) => State::Given(v),
        None if a.no_state => State::Skipped,
        None if builtin && state_dim > 0 => {
            eprintln!("note: the built-in policy's {state_dim}-D state is all zeros (give --state to set it)");
            State::Given(vec![0.0; state_dim])
        }
        None => State::Absent,
    };
    let request = Request {
        state,
        noise,
        seed: Some(a.seed),
        capture: a.dump.is_some(),
        prefix,
        ..Request::new(images, a.instruction.clone())
    };
    let chunk = Steps::new(&session).act(&request).map_err(|e| flagged(e, a))?.chunk;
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
        println!("adapter: {}", session.metadata.adapter);
        println!("{} actions × {} dims (weights {}):", chunk.horizon, chunk.action_dim, session.policy.dtype.name());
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
