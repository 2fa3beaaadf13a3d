//! A policy loaded on an engine ([`Session`]) and its compiled control steps ([`Steps`]): one per
//! distinct view geometry (and state or capture choice), compiled on first use and kept, the
//! oldest dropped when a new geometry needs room, so a client that changes its camera sizes pays
//! one compile, not one per step.

use crate::error::{Error, Field, Result};
use crate::metadata::{statistics_text, Metadata};
use crate::request::{Request, State};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use worldtokens_engine::{DeviceOptions, Engine};
use worldtokens_loader::limits::MAX_BATCH;
use worldtokens_loader::{ActionStatistics, Package};
use worldtokens_models::policy::{
    seeded_noise, ActionChunk, CompileOptions, CompiledPolicy, Observation, Policy, Prefix as ModelPrefix,
};
use worldtokens_models::ModelError;

/// Compiled steps kept at once: a geometry served at batches up to 8 holds four (1, 2, 4, 8),
/// and a second geometry must not evict them step by step.
const MAX_COMPILED: usize = 8;

/// How to open a [`Session`].
#[derive(Clone, Debug)]
pub struct Options {
    pub device: DeviceOptions,
    /// A package folder or a converted file.
    pub model: PathBuf,
    /// Storage dtype of the weight matrices (`None`: the converted file's, else bf16).
    pub dtype: Option<String>,
    /// Seed of each compiled step's own noise stream, for requests with neither noise nor seed.
    pub seed: u64,
    /// Longest instruction, in tokens, a compiled step accepts.
    pub max_instruction_tokens: usize,
    /// How requests share a step.
    pub batching: Batching,
}

impl Options {
    /// A model on these device options: bf16 unless the file says otherwise, seed 0, 64 tokens,
    /// batches as callers give them (`Batching::default`).
    pub fn new(device: DeviceOptions, model: PathBuf) -> Options {
        Options { device, model, dtype: None, seed: 0, max_instruction_tokens: 64, batching: Batching::default() }
    }
}

/// How requests share a control step.
#[derive(Clone, Debug)]
pub struct Batching {
    /// The most requests one step runs; a larger group (`Steps::act_batch`) runs as several.
    pub max_batch: usize,
    /// Whether requests queued one by one (`Runner::submit_to`) run together: `Some(window)`
    /// gathers up to `max_batch` of them, the first waiting at most `window` from its arrival for
    /// the others (requests that queued while the device was busy never wait more). `None` runs
    /// each alone, in arrival order.
    pub coalesce: Option<Duration>,
}

impl Default for Batching {
    /// Batches exactly as callers give them, up to the engine's limit; single requests alone.
    fn default() -> Batching {
        Batching { max_batch: MAX_BATCH, coalesce: None }
    }
}

impl Batching {
    /// The batch a step is compiled for to run `n` requests: the next power of two (within
    /// `max_batch`), so a server whose batches vary from 1 to 8 compiles four steps, not eight.
    /// The spare rows repeat the last request and are dropped; rows never see each other.
    pub fn compiled_size(&self, n: usize) -> usize {
        n.next_power_of_two().min(self.max_batch).max(n)
    }
}

/// An engine with a loaded policy.
pub struct Session {
    pub engine: Engine,
    pub policy: Policy,
    pub metadata: Metadata,
    seed: u64,
    max_instruction_tokens: usize,
    pub batching: Batching,
}

/// A request's action chunk and how long it took.
#[derive(Clone, Debug)]
pub struct Reply {
    /// The control step's chunk, its actions in robot units of the request's dataset (and the
    /// captured inputs when the request asked for them).
    pub chunk: ActionChunk,
    /// The whole request (compiling a new geometry included); the step alone is `chunk.total_ms`.
    pub infer_ms: f64,
    /// How many requests ran in the request's step (itself included).
    pub batch: usize,
}

impl Session {
    /// Open the engine and load the package (its notes go to stderr).
    pub fn open(opts: &Options) -> Result<Session> {
        let most = opts.batching.max_batch;
        if !(1..=MAX_BATCH).contains(&most) {
            return Err(Error::Model(ModelError::Input(format!(
                "the largest batch is {most}; it must be 1 to {MAX_BATCH}"
            ))));
        }
        let engine = Engine::new(&opts.device)?;
        let package = Package::open(&opts.model)?;
        package.notes.iter().for_each(|n| eprintln!("note: {n}"));
        let dtype = Policy::runtime_dtype(&package, opts.dtype.as_deref())?;
        let metadata = Metadata::of(&package, engine.gpu.describe(), opts.max_instruction_tokens);
        let policy = Policy::from_package(&engine, package, dtype)?;
        Ok(Session {
            engine,
            policy,
            metadata,
            seed: opts.seed,
            max_instruction_tokens: opts.max_instruction_tokens,
            batching: opts.batching.clone(),
        })
    }
}

/// Which compiled step serves a request.
#[derive(Clone, PartialEq, Eq)]
struct Geometry {
    view_sizes: Vec<(usize, usize)>,
    with_state: bool,
    capture: bool,
    /// The guided flow of real-time chunking (a request with a prefix).
    guidance: bool,
    /// The most requests the step takes at once.
    batch: usize,
}

/// The geometry a request needs, for one request at a time.
fn geometry(req: &Request) -> Geometry {
    Geometry {
        view_sizes: req.images.iter().map(|i| (i.width, i.height)).collect(),
        with_state: req.with_state(),
        capture: req.capture,
        guidance: req.prefix.is_some(),
        batch: 1,
    }
}

/// The compiled steps of a session.
pub struct Steps<'s> {
    session: &'s Session,
    compiled: Vec<(Geometry, CompiledPolicy<'s>)>,
    statistics: HashMap<String, ActionStatistics>,
}

impl<'s> Steps<'s> {
    pub fn new(session: &'s Session) -> Steps<'s> {
        Steps { session, compiled: Vec::new(), statistics: HashMap::new() }
    }

    /// Check the request, compile its geometry when it is new, run it.
    pub fn act(&mut self, req: &Request) -> Result<Reply> {
        let t0 = Instant::now();
        req.check(&self.session.metadata)?;
        let index = self.compiled_for_request(req, 1)?;
        let mut replies = self.run(index, &[req], t0)?;
        Ok(replies.remove(0))
    }

    /// Several requests at once: those of one geometry (view sizes, state or not) run together,
    /// up to `Batching::max_batch` per step, on a step compiled for their number rounded up
    /// (`Batching::compiled_size`), the others apart; each answer in its request's place. A
    /// request that does not fit the policy gets its own error and never fails the others: when a
    /// batch is refused, its requests run one by one, so each gets its own answer.
    pub fn act_batch(&mut self, reqs: &[Request]) -> Vec<Result<Reply>> {
        let t0 = Instant::now();
        let mut answers: Vec<Option<Result<Reply>>> = reqs.iter().map(|_| None).collect();
        let mut groups: Vec<(Geometry, Vec<usize>)> = Vec::new();
        for (i, r) in reqs.iter().enumerate() {
            if let Err(e) = r.check(&self.session.metadata) {
                answers[i] = Some(Err(e));
                continue;
            }
            // A capturing or guided request runs alone (both are batch-1 features).
            let key = geometry(r);
            let alone = r.capture || r.prefix.is_some();
            match groups.iter_mut().find(|(k, _)| *k == key && !alone) {
                Some((_, rows)) => rows.push(i),
                None => groups.push((key, vec![i])),
            }
        }
        let most = self.session.batching.max_batch;
        for rows in groups.iter().flat_map(|(_, rows)| rows.chunks(most)) {
            let batch: Vec<&Request> = rows.iter().map(|&i| &reqs[i]).collect();
            let size = self.session.batching.compiled_size(batch.len());
            let together = self.compiled_for_request(batch[0], size).and_then(|index| self.run(index, &batch, t0));
            match together {
                Ok(replies) => rows.iter().zip(replies).for_each(|(&i, r)| answers[i] = Some(Ok(r))),
                Err(_) if rows.len() > 1 => {
                    for &i in rows {
                        answers[i] = Some(self.act(&reqs[i]));
                    }
                }
                Err(e) => answers[rows[0]] = Some(Err(e)),
            }
        }
        answers.into_iter().map(|a| a.expect("every request answered")).collect()
    }

    /// Run checked requests of one geometry on compiled step `index` (compiled for at least as
    /// many), un-normalizing each with its dataset.
    fn run(&mut self, index: usize, reqs: &[&Request], t0: Instant) -> Result<Vec<Reply>> {
        let s = self.session;
        let m = &s.metadata;
        // The statistics each prefix is in: its request's dataset's (parsed now, read below).
        for r in reqs {
            if let (Some(key), Some(_)) = (&r.unnorm_key, &r.prefix) {
                self.statistics(key)?;
            }
        }
        let seeded: Vec<Option<Vec<f32>>> = reqs
            .iter()
            .map(|r| match (&r.noise, r.seed) {
                (None, Some(seed)) => Some(seeded_noise(seed, m.action_horizon * m.action_dim)),
                _ => None,
            })
            .collect();
        let obs: Vec<Observation> = reqs
            .iter()
            .zip(&seeded)
            .map(|(r, seeded)| Observation {
                images: &r.images,
                instruction: &r.instruction,
                state: match &r.state {
                    State::Given(v) => Some(v.as_slice()),
                    _ => None,
                },
                noise: r.noise.as_ref().map(|n| n.values.as_slice()).or(seeded.as_deref()),
                prefix: r.prefix.as_ref().map(|p| ModelPrefix {
                    actions: &p.actions,
                    delay: p.delay,
                    horizon: p.horizon.unwrap_or(p.rows()),
                    schedule: p.schedule,
                    max_guidance: p.max_guidance,
                    statistics: r.unnorm_key.as_ref().and_then(|k| self.statistics.get(k)),
                }),
            })
            .collect();
        let chunks = self.compiled[index].1.act_batch(&s.engine, &obs)?;
        let mut replies = Vec::with_capacity(chunks.len());
        for (r, mut chunk) in reqs.iter().zip(chunks) {
            if let Some(key) = &r.unnorm_key {
                chunk.actions = chunk.normalized.clone();
                self.statistics(key)?.unnormalize(s.policy.config().normalization_mode, &mut chunk.actions);
            }
            replies.push(Reply { chunk, infer_ms: t0.elapsed().as_secs_f64() * 1e3, batch: reqs.len() });
        }
        Ok(replies)
    }

    /// Compile the step for views of these sizes, `(width, height)` per camera, with or without a
    /// state token, before the first request needs it (a controller compiles at start-up, not in
    /// its first control period). A no-op when that step is already compiled.
    pub fn prepare(&mut self, view_sizes: &[(usize, usize)], with_state: bool) -> Result<()> {
        let cameras = &self.session.metadata.cameras;
        if view_sizes.len() != cameras.len() {
            return Err(Error::invalid(
                Field::Images,
                format!(
                    "{} view sizes given; the policy has {} cameras ({})",
                    view_sizes.len(),
                    cameras.len(),
                    cameras.join(", ")
                ),
            ));
        }
        let key = Geometry { view_sizes: view_sizes.to_vec(), with_state, capture: false, guidance: false, batch: 1 };
        self.compiled_for(key).map(|_| ())
    }

    /// The index of the compiled step for the request's geometry and `batch` requests like it,
    /// compiled when new.
    fn compiled_for_request(&mut self, req: &Request, batch: usize) -> Result<usize> {
        self.compiled_for(Geometry { batch, ..geometry(req) })
    }

    /// The index of the compiled step for a geometry, compiled when new.
    fn compiled_for(&mut self, key: Geometry) -> Result<usize> {
        if let Some(i) = self.compiled.iter().position(|(k, _)| *k == key) {
            return Ok(i);
        }
        let s = self.session;
        let opts = CompileOptions {
            max_instruction_tokens: s.max_instruction_tokens,
            with_state: key.with_state,
            seed: s.seed,
            capture: key.capture,
            batch: key.batch,
            guidance: key.guidance,
            ..CompileOptions::new(&key.view_sizes)
        };
        if key.guidance {
            eprintln!("note: compiling the guided step (real-time chunking) for this geometry, once");
        }
        let step = s.policy.compile(&s.engine, &opts)?;
        if self.compiled.len() == MAX_COMPILED {
            self.compiled.remove(0);
        }
        self.compiled.push((key, step));
        Ok(self.compiled.len() - 1)
    }

    /// The statistics of a dataset, parsed on first use.
    fn statistics(&mut self, key: &str) -> Result<&ActionStatistics> {
        if !self.statistics.contains_key(key) {
            let p = &self.session.policy;
            let text = statistics_text(&p.package).ok_or_else(|| {
                Error::invalid(
                    Field::UnnormKey,
                    format!("unnorm_key `{key}` given, but the package has no statistics file"),
                )
            })?;
            let parsed = ActionStatistics::parse(text, Some(key), p.config().action_head.action_dim)?;
            self.statistics.insert(key.to_string(), parsed);
        }
        Ok(&self.statistics[key])
    }
}
