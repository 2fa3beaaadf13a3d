//! The one thread that owns the device: it loads the policy, keeps one compiled control step per
//! distinct set of view sizes, and runs the connections' requests one after another, so several
//! clients share the GPU without interleaving their steps.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Instant;
use worldtokens_engine::{DType, DeviceOptions, Engine};
use worldtokens_loader::{ActionStatistics, Architecture, Package, Rgb8};
use worldtokens_models::policy::{CompileOptions, CompiledPolicy, Observation, Policy};

/// Compiled steps kept at once; the oldest goes when a new view geometry needs room.
const MAX_COMPILED: usize = 4;

/// One observation to act on, and where to send the answer.
pub struct Request {
    pub images: Vec<Rgb8>,
    pub instruction: String,
    pub state: Option<Vec<f32>>,
    /// (H × A) explicit initial noise; `None` draws it from the step's seeded generator.
    pub noise: Option<Vec<f32>>,
    /// The dataset whose statistics un-normalize the actions (`None`: the package's default).
    pub unnorm_key: Option<String>,
    pub reply: mpsc::Sender<Result<Reply, String>>,
}

/// An action chunk and how long it took.
pub struct Reply {
    /// H × A actions, row-major.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    /// The whole step on the worker (compiling a new geometry included).
    pub infer_ms: f64,
    /// GPU time per region where the adapter has timestamps.
    pub gpu_ms: Vec<(String, f64)>,
}

/// What the server tells each client on connect.
#[derive(Clone)]
pub struct Metadata {
    pub cameras: Vec<String>,
    /// The policy's own `image_size` resize, [W, H], when it has one.
    pub image_size: Option<[usize; 2]>,
    pub action_horizon: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    /// The datasets of the statistics file (possible `unnorm_key`s), and the default one.
    pub datasets: Vec<String>,
    pub default_dataset: Option<String>,
    pub architecture: &'static str,
    pub random_weights: bool,
    pub adapter: String,
}

pub struct Options {
    pub device: DeviceOptions,
    pub model: PathBuf,
    pub dtype: Option<String>,
    pub seed: u64,
    pub max_instruction_tokens: usize,
}

/// Start the worker; returns once the policy is loaded (or failed to), with the queue and the
/// metadata.
pub fn spawn(opts: Options) -> Result<(mpsc::Sender<Request>, Metadata), String> {
    let (tx, rx) = mpsc::channel::<Request>();
    let (ready_tx, ready_rx) = mpsc::channel::<Result<Metadata, String>>();
    std::thread::Builder::new()
        .name("worldtokens-device".into())
        .spawn(move || {
            let loaded = load(&opts);
            match loaded {
                Ok((engine, policy, meta)) => {
                    let _ = ready_tx.send(Ok(meta));
                    serve(&engine, &policy, &opts, rx);
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        })
        .map_err(|e| format!("cannot start the device thread: {e}"))?;
    let meta = ready_rx.recv().map_err(|_| "the device thread stopped while loading".to_string())??;
    Ok((tx, meta))
}

fn load(opts: &Options) -> Result<(Engine, Policy, Metadata), String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let engine = Engine::new(&opts.device).map_err(|e| err(&e))?;
    let package = Package::open(&opts.model).map_err(|e| err(&e))?;
    package.notes.iter().for_each(|n| eprintln!("note: {n}"));
    let dtype: DType = Policy::runtime_dtype(&package, opts.dtype.as_deref()).map_err(|e| err(&e))?;
    let datasets = statistics_text(&package)
        .and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok())
        .and_then(|v| v.as_object().map(|o| o.keys().cloned().collect()))
        .unwrap_or_default();
    let cfg = &package.policy;
    let meta = Metadata {
        cameras: cfg.cameras.clone(),
        image_size: cfg.image_size,
        action_horizon: cfg.action_head.action_horizon,
        action_dim: cfg.action_head.action_dim,
        state_dim: cfg.action_head.state_dim,
        datasets,
        default_dataset: cfg.statistics_dataset.clone(),
        architecture: match cfg.architecture {
            Architecture::WorldTokens => "world_tokens",
            Architecture::QwenGr00t => "qwen_gr00t",
        },
        random_weights: package.random_weights(),
        adapter: engine.gpu.describe(),
    };
    let policy = Policy::from_package(&engine, package, dtype).map_err(|e| err(&e))?;
    Ok((engine, policy, meta))
}

/// The statistics file's text, when the package has one.
fn statistics_text(p: &Package) -> Option<&str> {
    p.files.iter().find(|(n, _)| *n == p.policy.statistics_file).map(|(_, t)| t.as_str())
}

fn serve(e: &Engine, policy: &Policy, opts: &Options, rx: mpsc::Receiver<Request>) {
    let mut compiled: Vec<(Vec<(usize, usize)>, CompiledPolicy)> = Vec::new();
    let mut stats: HashMap<String, ActionStatistics> = HashMap::new();
    for req in rx {
        let t0 = Instant::now();
        let result = step(e, policy, opts, &mut compiled, &mut stats, &req).map(|mut r| {
            r.infer_ms = t0.elapsed().as_secs_f64() * 1e3;
            r
        });
        let _ = req.reply.send(result);
    }
}

fn step<'p>(
    e: &Engine,
    policy: &'p Policy,
    opts: &Options,
    compiled: &mut Vec<(Vec<(usize, usize)>, CompiledPolicy<'p>)>,
    stats: &mut HashMap<String, ActionStatistics>,
    req: &Request,
) -> Result<Reply, String> {
    let head = &policy.config().action_head;
    let sizes: Vec<(usize, usize)> = req.images.iter().map(|i| (i.width, i.height)).collect();
    let with_state = head.state_dim > 0;
    if with_state && req.state.is_none() {
        return Err(format!("the policy needs a state of {} values with every observation", head.state_dim));
    }
    let index = match compiled.iter().position(|(k, _)| *k == sizes) {
        Some(i) => i,
        None => {
            let copts = CompileOptions {
                max_instruction_tokens: opts.max_instruction_tokens,
                with_state,
                seed: opts.seed,
                ..CompileOptions::new(&sizes)
            };
            let step = policy.compile(e, &copts).map_err(|e| e.to_string())?;
            if compiled.len() == MAX_COMPILED {
                compiled.remove(0);
            }
            compiled.push((sizes, step));
            compiled.len() - 1
        }
    };
    let state = if with_state { req.state.as_deref() } else { None };
    let obs = Observation { images: &req.images, instruction: &req.instruction, state, noise: req.noise.as_deref() };
    let chunk = compiled[index].1.act(e, &obs).map_err(|e| e.to_string())?;
    let actions = match &req.unnorm_key {
        None => chunk.actions,
        Some(key) => {
            if !stats.contains_key(key) {
                let text = statistics_text(&policy.package)
                    .ok_or_else(|| format!("unnorm_key `{key}` given, but the package has no statistics file"))?;
                let s = ActionStatistics::parse(text, Some(key), head.action_dim).map_err(|e| e.to_string())?;
                stats.insert(key.clone(), s);
            }
            let mut a = chunk.normalized.clone();
            stats[key].unnormalize(policy.config().normalization_mode, &mut a);
            a
        }
    };
    Ok(Reply { actions, horizon: chunk.horizon, action_dim: chunk.action_dim, infer_ms: 0.0, gpu_ms: chunk.gpu_ms })
}
