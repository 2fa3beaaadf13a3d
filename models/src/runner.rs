//! A policy on a thread of its own that owns the device: it loads the package, keeps one compiled
//! control step per distinct set of view sizes, and runs requests one after another, so several
//! callers (the websocket server's connections, Python threads) share one GPU without
//! interleaving their steps, and a caller can wait without holding anything (a socket's pings, the
//! Python GIL).

use crate::error::{ModelError, Result};
use crate::policy::{seeded_noise, CompileOptions, CompiledPolicy, Observation, Policy};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::Instant;
use worldtokens_engine::{DType, DeviceOptions, Engine};
use worldtokens_loader::{ActionStatistics, Architecture, Package, Rgb8};

/// Compiled steps kept at once; the oldest goes when a new view geometry needs room.
const MAX_COMPILED: usize = 4;

/// One observation to act on, and where to send the answer.
pub struct Request {
    pub images: Vec<Rgb8>,
    pub instruction: String,
    pub state: Option<Vec<f32>>,
    /// (H × A) explicit initial noise; `None`: [`seeded_noise`] of `seed` where there is one,
    /// else the step's own seeded generator.
    pub noise: Option<Vec<f32>>,
    /// The seed of this request's noise when it brings none (see [`seeded_noise`]).
    pub seed: Option<u64>,
    /// The dataset whose statistics un-normalize the actions (`None`: the package's default).
    pub unnorm_key: Option<String>,
}

struct Job {
    request: Request,
    reply: mpsc::Sender<Result<Reply>>,
}

/// An action chunk and how long it took.
#[derive(Clone, Debug)]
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

/// What a policy is, for clients: cameras, chunk shape, state, datasets.
#[derive(Clone, Debug)]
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

/// How to start a [`Runner`].
pub struct Options {
    pub device: DeviceOptions,
    pub model: PathBuf,
    pub dtype: Option<String>,
    pub seed: u64,
    pub max_instruction_tokens: usize,
}

/// A running policy thread. Cloning gives another handle to the same thread; the thread ends when
/// the last handle is dropped.
#[derive(Clone)]
pub struct Runner {
    queue: mpsc::Sender<Job>,
    pub metadata: Metadata,
}

impl Runner {
    /// Start the thread; returns once the policy is loaded (or failed to load).
    pub fn start(opts: Options) -> Result<Runner> {
        let (queue, metadata) = spawn(opts)?;
        Ok(Runner { queue, metadata })
    }

    /// Queue a request; the answer arrives on the returned channel.
    pub fn submit(&self, request: Request) -> Result<mpsc::Receiver<Result<Reply>>> {
        let (reply, rx) = mpsc::channel();
        self.queue.send(Job { request, reply }).map_err(|_| stopped())?;
        Ok(rx)
    }

    /// Run a request and wait for its answer.
    pub fn act(&self, request: Request) -> Result<Reply> {
        self.submit(request)?.recv().map_err(|_| stopped())?
    }
}

fn stopped() -> ModelError {
    ModelError::Input("the policy thread has stopped".into())
}

fn spawn(opts: Options) -> Result<(mpsc::Sender<Job>, Metadata)> {
    let (tx, rx) = mpsc::channel::<Job>();
    let (ready_tx, ready_rx) = mpsc::channel::<Result<Metadata>>();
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
        .map_err(|e| ModelError::Input(format!("cannot start the policy thread: {e}")))?;
    let meta = ready_rx.recv().map_err(|_| ModelError::Input("the policy thread stopped while loading".into()))??;
    Ok((tx, meta))
}

fn load(opts: &Options) -> Result<(Engine, Policy, Metadata)> {
    let engine = Engine::new(&opts.device)?;
    let package = Package::open(&opts.model)?;
    package.notes.iter().for_each(|n| eprintln!("note: {n}"));
    let dtype: DType = Policy::runtime_dtype(&package, opts.dtype.as_deref())?;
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
    let policy = Policy::from_package(&engine, package, dtype)?;
    Ok((engine, policy, meta))
}

/// The statistics file's text, when the package has one.
fn statistics_text(p: &Package) -> Option<&str> {
    p.files.iter().find(|(n, _)| *n == p.policy.statistics_file).map(|(_, t)| t.as_str())
}

fn serve(e: &Engine, policy: &Policy, opts: &Options, rx: mpsc::Receiver<Job>) {
    let mut compiled: Vec<(Vec<(usize, usize)>, CompiledPolicy)> = Vec::new();
    let mut stats: HashMap<String, ActionStatistics> = HashMap::new();
    for job in rx {
        let t0 = Instant::now();
        let result = step(e, policy, opts, &mut compiled, &mut stats, &job.request).map(|mut r| {
            r.infer_ms = t0.elapsed().as_secs_f64() * 1e3;
            r
        });
        let _ = job.reply.send(result);
    }
}

fn step<'p>(
    e: &Engine,
    policy: &'p Policy,
    opts: &Options,
    compiled: &mut Vec<(Vec<(usize, usize)>, CompiledPolicy<'p>)>,
    stats: &mut HashMap<String, ActionStatistics>,
    req: &Request,
) -> Result<Reply> {
    let head = &policy.config().action_head;
    let sizes: Vec<(usize, usize)> = req.images.iter().map(|i| (i.width, i.height)).collect();
    let with_state = head.state_dim > 0;
    if with_state && req.state.is_none() {
        return Err(ModelError::Input(format!(
            "the policy needs a state of {} values with every observation",
            head.state_dim
        )));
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
            let step = policy.compile(e, &copts)?;
            if compiled.len() == MAX_COMPILED {
                compiled.remove(0);
            }
            compiled.push((sizes, step));
            compiled.len() - 1
        }
    };
    let state = if with_state { req.state.as_deref() } else { None };
    let seeded = match (&req.noise, req.seed) {
        (None, Some(seed)) => Some(seeded_noise(seed, head.action_horizon * head.action_dim)),
        _ => None,
    };
    let noise = req.noise.as_deref().or(seeded.as_deref());
    let obs = Observation { images: &req.images, instruction: &req.instruction, state, noise };
    let chunk = compiled[index].1.act(e, &obs)?;
    let actions = match &req.unnorm_key {
        None => chunk.actions,
        Some(key) => {
            if !stats.contains_key(key) {
                let text = statistics_text(&policy.package).ok_or_else(|| {
                    ModelError::Input(format!("unnorm_key `{key}` given, but the package has no statistics file"))
                })?;
                let s = ActionStatistics::parse(text, Some(key), head.action_dim)?;
                stats.insert(key.clone(), s);
            }
            let mut a = chunk.normalized.clone();
            stats[key].unnormalize(policy.config().normalization_mode, &mut a);
            a
        }
    };
    Ok(Reply { actions, horizon: chunk.horizon, action_dim: chunk.action_dim, infer_ms: 0.0, gpu_ms: chunk.gpu_ms })
}
