//! Kernel choices measured on the adapter at hand (docs/DESIGN.md, "Tuning per adapter").
//!
//! A launcher with more than one kernel for an operation (the register, tiled SIMT, f16 SIMT and
//! cooperative-matrix GEMMs; the row-per-invocation and flash attention kernels) asks the engine
//! which one to record for its shape. The engine answers from, in order: a choice measured in this
//! process; the on-disk cache of this adapter, driver and engine build; a fresh measurement, when
//! the adapter has GPU timestamps and the mode allows it (hardware adapters by default); or the
//! fixed table (`Tuning`). A measurement times every candidate that records and compiles on this
//! device on random inputs of the shape, checks each one's result against the reference kernel
//! (register GEMM, row attention) and keeps the fastest that agrees. The fixed table's choice wins
//! any near tie, so a tuned software adapter keeps today's kernels unless another is clearly
//! faster.

use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::kernels::GemmPath;
use crate::rng::SplitMix64;
use crate::tensor::{DType, Tensor};
use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// When the engine measures kernels instead of taking its fixed table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Autotune {
    /// Cached choices where there are any; a shape without one is measured on hardware adapters
    /// with timestamps and takes the fixed table on software adapters.
    #[default]
    Auto,
    /// Measure every shape without a cached choice, on any adapter with timestamps.
    On,
    /// Measure every shape again, replacing the cached choices (`worldtokens tune --force`).
    Force,
    /// The fixed table only; the cache is neither read nor written.
    Off,
}

impl Autotune {
    /// `auto`, `on`, `force` or `off` (the values of `WORLDTOKENS_TUNE`).
    pub fn parse(s: &str) -> Result<Autotune> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Autotune::Auto),
            "on" => Ok(Autotune::On),
            "force" => Ok(Autotune::Force),
            "off" => Ok(Autotune::Off),
            _ => Err(Error::Device(format!("WORLDTOKENS_TUNE={s}: expected `auto`, `on`, `force` or `off`"))),
        }
    }

    /// The options' mode, else `WORLDTOKENS_TUNE`, else `Auto`.
    pub fn resolve(option: Option<Autotune>) -> Result<Autotune> {
        match (option, std::env::var("WORLDTOKENS_TUNE").ok().filter(|v| !v.is_empty())) {
            (Some(m), _) => Ok(m),
            (None, Some(v)) => Autotune::parse(&v),
            (None, None) => Ok(Autotune::Auto),
        }
    }
}

/// What a GEMM's kernel choice depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GemmShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub wdt: DType,
    /// A gated unit: W holds 2N rows.
    pub glu: bool,
    pub batches: usize,
    /// Whether the weight may be rounded to f16 (no value beyond f16's range): only then are the
    /// f16 paths candidates.
    pub half_ok: bool,
}

impl Shape for GemmShape {
    type Kernel = GemmKernel;
    const OP: &'static str = "gemm";
    fn order(&self) -> impl Ord {
        (self.m, self.n, self.k, self.batches, self.glu, self.half_ok, self.wdt.name())
    }
    fn kernel_name(k: GemmKernel) -> String {
        k.name()
    }
    fn table(t: &mut Tuner) -> &mut Table<Self> {
        &mut t.gemms
    }
}

/// As the cache file writes it (after `gemm `), and reports show it.
impl std::fmt::Display for GemmShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "m={} n={} k={} wdt={} glu={} batches={} half={}",
            self.m,
            self.n,
            self.k,
            self.wdt.name(),
            self.glu as u8,
            self.batches,
            self.half_ok as u8
        )
    }
}

/// A GEMM kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmKernel {
    /// gemm.wgsl (split-K for few rows).
    Register,
    Tiled(GemmPath),
}

impl GemmKernel {
    pub fn name(self) -> String {
        match self {
            GemmKernel::Register => "register".into(),
            GemmKernel::Tiled(GemmPath::Simt) => "simt".into(),
            GemmKernel::Tiled(GemmPath::SimtHalf) => "simt16".into(),
            GemmKernel::Tiled(GemmPath::Coop { cm }) => format!("coop{cm}"),
            GemmKernel::Tiled(GemmPath::CoopTwin { cm }) => format!("twin{cm}"),
        }
    }

    fn parse(s: &str) -> Option<GemmKernel> {
        Some(match s {
            "register" => GemmKernel::Register,
            "simt" => GemmKernel::Tiled(GemmPath::Simt),
            "simt16" => GemmKernel::Tiled(GemmPath::SimtHalf),
            "coop16" => GemmKernel::Tiled(GemmPath::Coop { cm: 16 }),
            "coop8" => GemmKernel::Tiled(GemmPath::Coop { cm: 8 }),
            _ => return None,
        })
    }

    /// Operands rounded to f16 (results within 1e-2, not f32 rounding, of the reference).
    fn half(self) -> bool {
        matches!(self, GemmKernel::Tiled(p) if p != GemmPath::Simt)
    }
}

/// What an attention's kernel choice depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AttentionShape {
    pub sq: usize,
    pub skv: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub causal: bool,
}

impl Shape for AttentionShape {
    type Kernel = AttentionKernel;
    const OP: &'static str = "attention";
    fn order(&self) -> impl Ord {
        (self.sq, self.skv, self.heads, self.kv_heads, self.head_dim, self.causal)
    }
    fn kernel_name(k: AttentionKernel) -> String {
        k.name()
    }
    fn table(t: &mut Tuner) -> &mut Table<Self> {
        &mut t.attention
    }
}

/// As the cache file writes it (after `attention `), and reports show it.
impl std::fmt::Display for AttentionShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "sq={} skv={} heads={} kv_heads={} d={} causal={}",
            self.sq, self.skv, self.heads, self.kv_heads, self.head_dim, self.causal as u8
        )
    }
}

/// An attention kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKernel {
    /// attention.wgsl: one query row per invocation.
    Rows,
    /// flash.wgsl: a block of query rows per workgroup, K/V tiles in workgroup memory; with
    /// `split` ≥ 2, the keys in that many runs and a combine pass (split-KV).
    Flash { split: u32 },
}

impl AttentionKernel {
    pub fn name(self) -> String {
        match self {
            AttentionKernel::Rows => "rows".into(),
            AttentionKernel::Flash { split: 0 } => "flash".into(),
            AttentionKernel::Flash { split } => format!("flash{split}"),
        }
    }

    fn parse(s: &str) -> Option<AttentionKernel> {
        match s {
            "rows" => Some(AttentionKernel::Rows),
            "flash" => Some(AttentionKernel::Flash { split: 0 }),
            _ => {
                let split = s.strip_prefix("flash")?.parse().ok()?;
                crate::kernels::SPLITS.contains(&split).then_some(AttentionKernel::Flash { split })
            }
        }
    }
}

/// One candidate of a measurement: its median GPU time per dispatch in microseconds, or why it
/// was not eligible (did not record or compile here, or disagreed with the reference).
#[derive(Clone, Debug, PartialEq)]
pub struct Timing {
    pub kernel: String,
    pub result: std::result::Result<f64, String>,
}

/// A choice and the measurement behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice<K> {
    pub kernel: K,
    pub timings: Vec<Timing>,
    /// Read from the cache file rather than measured by this process.
    pub cached: bool,
}

/// What the engine chose per shape, for `worldtokens tune` and bench reports.
#[derive(Clone, Debug, Default)]
pub struct TuningReport {
    pub mode: Autotune,
    /// The cache file, when the engine has one.
    pub file: Option<PathBuf>,
    /// Why the cache file was not used (unreadable, another adapter or build, malformed).
    pub note: Option<String>,
    pub gemms: Vec<(GemmShape, Choice<GemmKernel>)>,
    pub attention: Vec<(AttentionShape, Choice<AttentionKernel>)>,
    /// Shapes measured by this process (the others came from the cache).
    pub measured: usize,
    /// Why a measured choice could not be written to the cache, if it could not.
    pub save_error: Option<String>,
}

/// A kind of shape the tuner keeps choices for, and the kernels it chooses among.
pub(crate) trait Shape: Copy + Eq + std::hash::Hash + std::fmt::Display + std::fmt::Debug {
    type Kernel: Copy + std::fmt::Debug;
    /// The first word of its lines in the cache file.
    const OP: &'static str;
    /// The order of the cache file's lines and of reports.
    fn order(&self) -> impl Ord;
    fn kernel_name(k: Self::Kernel) -> String;
    fn table(t: &mut Tuner) -> &mut Table<Self>;
}

/// The choices for one kind of shape.
#[derive(Debug)]
pub(crate) struct Table<S: Shape> {
    choices: HashMap<S, Choice<S::Kernel>>,
    /// Shapes launchers asked about in this process (the report lists these, not the whole file).
    asked: HashSet<S>,
}

impl<S: Shape> Default for Table<S> {
    fn default() -> Self {
        Table { choices: HashMap::new(), asked: HashSet::new() }
    }
}

impl<S: Shape> Table<S> {
    fn sorted(&self) -> Vec<(&S, &Choice<S::Kernel>)> {
        let mut all: Vec<_> = self.choices.iter().collect();
        all.sort_by_key(|(s, _)| s.order());
        all
    }

    /// The choices asked about in this process, in order.
    fn asked(&self) -> Vec<(S, Choice<S::Kernel>)> {
        self.sorted().into_iter().filter(|(s, _)| self.asked.contains(s)).map(|(s, c)| (*s, c.clone())).collect()
    }

    /// Its lines of the cache file.
    fn write(&self, text: &mut String) {
        for (shape, c) in self.sorted() {
            let _ = writeln!(text, "{} {shape} -> {}{}", S::OP, S::kernel_name(c.kernel), timings_text(&c.timings));
        }
    }
}

/// The engine's tuning state.
#[derive(Debug, Default)]
pub(crate) struct Tuner {
    mode: Autotune,
    /// Whether fresh measurements may be made here (timestamps, and the mode allows it).
    measure: bool,
    file: Option<PathBuf>,
    identity: String,
    note: Option<String>,
    gemms: Table<GemmShape>,
    attention: Table<AttentionShape>,
    save_error: Option<String>,
}

/// The first line of a cache file; its format version follows.
const MAGIC: &str = "worldtokens-kernel-choices 1";
/// Cache files are small (a line per shape); anything larger is not one.
const MAX_FILE: u64 = 1 << 20;
/// Runs of each candidate's graph; the median is kept.
const RUNS: usize = 5;
/// Dispatches per run, so one run is long enough for timestamps to resolve.
const REPS: usize = 4;
/// A fixed-table choice within this factor of the fastest is kept (near ties do not flip).
const TIE: f64 = 1.05;

impl Tuner {
    pub(crate) fn new(engine_identity: String, mode: Autotune, folder: Option<&Path>, can_measure: bool) -> Tuner {
        let measure = can_measure && mode != Autotune::Off;
        let mut t = Tuner { mode, measure, identity: engine_identity, ..Tuner::default() };
        if mode == Autotune::Off {
            return t;
        }
        if let Some(dir) = folder {
            let file = dir.join("kernels").join(format!("{:016x}.txt", fnv(t.identity.as_bytes())));
            // Force reads the file too: the shapes it measures again replace their lines, the
            // others (another policy's) are kept.
            if let Err(note) = t.load(&file) {
                t.note = Some(format!("{}: {note}; measuring again", file.display()));
            }
            t.file = Some(file);
        }
        t
    }

    /// Read the cache file (a missing file is no note).
    fn load(&mut self, file: &Path) -> std::result::Result<(), String> {
        let meta = match std::fs::metadata(file) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(e.to_string()),
        };
        if !meta.is_file() || meta.len() > MAX_FILE {
            return Err(format!("not a regular file of at most {MAX_FILE} bytes"));
        }
        let text = std::fs::read_to_string(file).map_err(|e| e.to_string())?;
        let mut lines = text.lines();
        if lines.next() != Some(MAGIC) {
            return Err("not a kernel choice file of this format".into());
        }
        let mut identity = String::new();
        let mut entries = Vec::new();
        for line in lines {
            if let Some(rest) = line.strip_prefix("# ") {
                identity.push_str(rest);
                identity.push('\n');
            } else if !line.trim().is_empty() {
                entries.push(line);
            }
        }
        if identity != self.identity {
            return Err("written for another adapter, driver or engine build".into());
        }
        // All or nothing: a file with one bad line is not half used.
        let mut staged = Tuner { identity: self.identity.clone(), ..Tuner::default() };
        for (i, line) in entries.into_iter().enumerate() {
            if !staged.parse_entry(line) {
                return Err(format!("line {} is malformed", i + 2 + self.identity.lines().count()));
            }
        }
        self.gemms.choices.extend(staged.gemms.choices);
        self.attention.choices.extend(staged.attention.choices);
        Ok(())
    }

    fn parse_entry(&mut self, line: &str) -> bool {
        let Some((shape, rest)) = line.split_once(" -> ") else { return false };
        let mut words = rest.split_whitespace();
        let Some(choice) = words.next() else { return false };
        let timings: Option<Vec<Timing>> = words.map(parse_timing).collect();
        let Some(timings) = timings else { return false };
        let mut fields = shape.split_whitespace();
        let kind = fields.next();
        let mut kv = HashMap::new();
        for f in fields {
            let Some((k, v)) = f.split_once('=') else { return false };
            kv.insert(k, v);
        }
        let num = |k: &str| kv.get(k).and_then(|v| v.parse::<usize>().ok());
        let flag = |k: &str| num(k).filter(|&v| v <= 1).map(|v| v == 1);
        match kind {
            Some("gemm") => {
                let wdt = kv.get("wdt").and_then(|v| DType::parse(v).ok());
                let (Some(m), Some(n), Some(k), Some(wdt), Some(glu), Some(batches), Some(half_ok), Some(kernel)) = (
                    num("m"),
                    num("n"),
                    num("k"),
                    wdt,
                    flag("glu"),
                    num("batches"),
                    flag("half"),
                    GemmKernel::parse(choice),
                ) else {
                    return false;
                };
                // An f16 path for a weight f16 cannot hold is never a valid choice.
                if kernel.half() && !half_ok {
                    return false;
                }
                let shape = GemmShape { m, n, k, wdt, glu, batches, half_ok };
                self.gemms.choices.insert(shape, Choice { kernel, timings, cached: true });
                true
            }
            Some("attention") => {
                let (Some(sq), Some(skv), Some(heads), Some(kv_heads), Some(head_dim), Some(causal), Some(kernel)) = (
                    num("sq"),
                    num("skv"),
                    num("heads"),
                    num("kv_heads"),
                    num("d"),
                    flag("causal"),
                    AttentionKernel::parse(choice),
                ) else {
                    return false;
                };
                let shape = AttentionShape { sq, skv, heads, kv_heads, head_dim, causal };
                self.attention.choices.insert(shape, Choice { kernel, timings, cached: true });
                true
            }
            _ => false,
        }
    }

    fn text(&self) -> String {
        let mut s = format!("{MAGIC}\n");
        for line in self.identity.lines() {
            let _ = writeln!(s, "# {line}");
        }
        self.gemms.write(&mut s);
        self.attention.write(&mut s);
        s
    }

    /// Write every choice to the cache file: a uniquely named temporary file beside it, renamed
    /// over it, so a reader never sees half a file and no file of the user's is touched.
    fn save(&mut self) {
        let Some(file) = self.file.clone() else { return };
        let result = (|| -> std::io::Result<()> {
            let dir = file.parent().unwrap_or(Path::new("."));
            std::fs::create_dir_all(dir)?;
            let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
            let tmp = dir.join(format!(
                ".{}.{}-{nanos}.partial",
                file.file_name().and_then(|n| n.to_str()).unwrap_or("kernels"),
                std::process::id()
            ));
            let written = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&tmp)
                .and_then(|mut f| std::io::Write::write_all(&mut f, self.text().as_bytes()));
            if let Err(e) = written.and_then(|_| std::fs::rename(&tmp, &file)) {
                let _ = std::fs::remove_file(&tmp);
                return Err(e);
            }
            Ok(())
        })();
        self.save_error = result.err().map(|e| format!("writing {}: {e}", file.display()));
    }
}

fn timings_text(t: &[Timing]) -> String {
    t.iter()
        .map(|t| match &t.result {
            Ok(us) => format!(" {}={us:.2}", t.kernel),
            Err(_) => format!(" {}=-", t.kernel),
        })
        .collect()
}

fn parse_timing(w: &str) -> Option<Timing> {
    let (kernel, v) = w.split_once('=')?;
    let result =
        if v == "-" { Err("not eligible".into()) } else { Ok(v.parse::<f64>().ok().filter(|v| v.is_finite())?) };
    Some(Timing { kernel: kernel.to_string(), result })
}

/// FNV-1a: a stable hash for file names and the kernels' fingerprint (std's hasher is not
/// stable across releases).
pub(crate) fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100000001b3))
}

/// Largest deviation from `reference`, relative to its largest magnitude (NaN anywhere: infinite).
fn deviation(reference: &[f32], other: &[f32]) -> f64 {
    let scale = reference.iter().fold(0f64, |m, v| m.max(v.abs() as f64)).max(1e-30);
    let mut worst = 0f64;
    for (a, b) in reference.iter().zip(other) {
        let d = (*a as f64 - *b as f64).abs();
        if !d.is_finite() {
            return f64::INFINITY;
        }
        worst = worst.max(d);
    }
    if reference.len() != other.len() {
        return f64::INFINITY;
    }
    worst / scale
}

/// Median GPU milliseconds of `graph` per dispatch repetition, and its output.
fn time_graph(graph: &crate::graph::Graph) -> Result<(f64, Vec<f32>)> {
    let mut times = Vec::with_capacity(RUNS);
    let mut out = Vec::new();
    graph.run()?; // warm-up: first-use costs stay out of the timing
    for _ in 0..RUNS {
        let r = graph.run()?;
        let ms: f64 = r.gpu_ms.iter().map(|(_, ms)| ms).sum();
        times.push(ms / REPS as f64);
        out = r.outputs.into_iter().next().unwrap_or_default();
    }
    times.sort_by(f64::total_cmp);
    Ok((times[RUNS / 2], out))
}

/// Time every candidate `record` admits, check each against the first (the reference), and keep
/// the fastest that agrees within its tolerance; `fixed` wins a near tie.
fn pick<K: Copy + PartialEq>(
    engine: &Engine,
    candidates: &[(K, String, f64)],
    fixed: K,
    record: &dyn Fn(&mut crate::graph::Recorder, K, &Tensor) -> Result<()>,
    out_shape: &[usize],
) -> Result<Choice<K>> {
    let mut timings = Vec::new();
    let mut reference: Option<Vec<f32>> = None;
    let mut best: Option<(K, f64)> = None;
    let mut fixed_us = None;
    for (i, (kernel, name, tol)) in candidates.iter().enumerate() {
        let y = engine.zeros(&format!("tuning output {name}"), out_shape)?;
        let built = (|| {
            let mut rec = engine.recorder();
            for _ in 0..REPS {
                record(&mut rec, *kernel, &y)?;
            }
            rec.output(&y)?;
            rec.finish()
        })();
        let result = built.and_then(|g| time_graph(&g));
        // A device lost while measuring is not a candidate's failure.
        engine.check_device()?;
        let result = match result {
            Err(e) => Err(e.to_string()),
            Ok((ms, out)) => match &reference {
                None if i == 0 => {
                    reference = Some(out);
                    Ok(ms * 1e3)
                }
                None => Err("the reference kernel did not run".into()),
                Some(r) => {
                    let dev = deviation(r, &out);
                    if dev <= *tol {
                        Ok(ms * 1e3)
                    } else {
                        Err(format!("deviates {dev:.2e} from the reference (tolerance {tol:.0e})"))
                    }
                }
            },
        };
        if let Ok(us) = result {
            if best.is_none_or(|(_, b)| us < b) {
                best = Some((*kernel, us));
            }
            if *kernel == fixed {
                fixed_us = Some(us);
            }
        }
        timings.push(Timing { kernel: name.clone(), result });
    }
    let kernel = match (best, fixed_us) {
        (Some((_, b)), Some(f)) if f <= b * TIE => fixed,
        (Some((k, _)), _) => k,
        (None, _) => fixed,
    };
    Ok(Choice { kernel, timings, cached: false })
}

impl Engine {
    /// What this engine chose for every shape its launchers asked about (measured, or read from
    /// the cache), and where the choices are cached.
    pub fn tuning_report(&self) -> TuningReport {
        let t = self.tuner.lock().unwrap_or_else(|p| p.into_inner());
        let gemms = t.gemms.asked();
        let attention = t.attention.asked();
        TuningReport {
            mode: t.mode,
            file: t.file.clone(),
            note: t.note.clone(),
            measured: gemms.iter().filter(|(_, c)| !c.cached).count()
                + attention.iter().filter(|(_, c)| !c.cached).count(),
            gemms,
            attention,
            save_error: t.save_error.clone(),
        }
    }

    /// The GEMM kernel for `shape`: tuned, cached, or `fixed` (see the module's comment).
    pub(crate) fn gemm_kernel(&self, shape: GemmShape, fixed: GemmKernel) -> Result<GemmKernel> {
        if self.tuning.gemm_forced {
            return Ok(fixed);
        }
        // A cached choice this device cannot run (another file's, edited by hand) is ignored.
        self.choose(shape, fixed, |k| self.can_run(k), || self.measure_gemm(shape, fixed))
    }

    /// Whether this device can run a GEMM kernel (what a cached choice must pass).
    fn can_run(&self, k: GemmKernel) -> bool {
        match k {
            GemmKernel::Register | GemmKernel::Tiled(GemmPath::Simt) => true,
            GemmKernel::Tiled(GemmPath::SimtHalf) => self.caps.f16,
            GemmKernel::Tiled(GemmPath::Coop { cm }) => self.caps.coop_f16 == Some(cm),
            GemmKernel::Tiled(GemmPath::CoopTwin { .. }) => false,
        }
    }

    /// The attention kernel for `shape`: tuned, cached, or `fixed`.
    pub(crate) fn attention_kernel(&self, shape: AttentionShape, fixed: AttentionKernel) -> Result<AttentionKernel> {
        self.choose(shape, fixed, |_| true, || self.measure_attention(shape, fixed))
    }

    /// The kernel for `shape`: this process's or the cache's choice where `usable` accepts it
    /// (unless forced to measure again), else a measurement where one may be made, else `fixed`.
    fn choose<S: Shape>(
        &self,
        shape: S,
        fixed: S::Kernel,
        usable: impl Fn(S::Kernel) -> bool,
        measure: impl FnOnce() -> Result<Choice<S::Kernel>>,
    ) -> Result<S::Kernel> {
        let lock = || self.tuner.lock().map_err(|_| Error::Gpu("tuning state poisoned".into()));
        {
            let mut t = lock()?;
            let force = t.mode == Autotune::Force;
            let table = S::table(&mut t);
            if let Some(c) = table.choices.get(&shape).filter(|c| !(force && c.cached) && usable(c.kernel)) {
                let kernel = c.kernel;
                table.asked.insert(shape);
                return Ok(kernel);
            }
            if !t.measure {
                return Ok(fixed);
            }
        }
        // Measured without the lock: a measurement records and runs graphs of its own.
        let choice = measure()?;
        let kernel = choice.kernel;
        let mut t = lock()?;
        let table = S::table(&mut t);
        table.choices.insert(shape, choice);
        table.asked.insert(shape);
        t.save();
        Ok(kernel)
    }

    fn measure_gemm(&self, s: GemmShape, fixed: GemmKernel) -> Result<Choice<GemmKernel>> {
        use crate::kernels::{Batch, Epilogue};
        let mut kernels = vec![GemmKernel::Register, GemmKernel::Tiled(GemmPath::Simt)];
        if s.half_ok {
            if self.caps.f16 {
                kernels.push(GemmKernel::Tiled(GemmPath::SimtHalf));
            }
            kernels.extend(GemmPath::coop_for(&self.caps).map(GemmKernel::Tiled));
        }
        let candidates: Vec<_> = kernels.iter().map(|&k| (k, k.name(), if k.half() { 2e-2 } else { 1e-4 })).collect();
        let mut rng = SplitMix64::new(0x7475_6e65 ^ (s.m * 31 + s.n * 7 + s.k) as u64);
        let w_rows = s.n * if s.glu { 2 } else { 1 };
        let x = self.upload("tuning x", &[s.m, s.k], &rng.vec(s.m * s.k, 1.0))?;
        let w = self.upload_weight_counted(
            "tuning W",
            &[s.batches * w_rows, s.k],
            s.wdt,
            &rng.vec(s.batches * w_rows * s.k, 1.0 / (s.k as f32).sqrt()),
            false,
        )?;
        let ep = if s.glu { Epilogue::SWIGLU } else { Epilogue::NONE };
        let batch = Batch { count: s.batches, x: 0, w_rows, y: s.m * s.n, bias: 0, norm: 0 };
        let record = |rec: &mut crate::graph::Recorder, k: GemmKernel, y: &Tensor| -> Result<()> {
            let w0 = w.slice_rows(0, w_rows)?;
            let y0 = y.slice_rows(0, s.m)?;
            let b = (s.batches > 1).then_some(&batch);
            crate::kernels::record_gemm_on(rec, &x, &w0, &y0, ep, b, k)
        };
        pick(self, &candidates, fixed, &record, &[s.batches * s.m, s.n])
    }

    fn measure_attention(&self, s: AttentionShape, fixed: AttentionKernel) -> Result<Choice<AttentionKernel>> {
        let mut kernels = vec![AttentionKernel::Rows, AttentionKernel::Flash { split: 0 }];
        kernels.extend(
            crate::kernels::split_candidates(s.sq, s.skv, s.heads, s.head_dim)
                .into_iter()
                .map(|split| AttentionKernel::Flash { split }),
        );
        let candidates: Vec<_> = kernels.iter().map(|&k| (k, k.name(), 1e-4)).collect();
        let mut rng = SplitMix64::new(0x6174_746e ^ (s.sq * 31 + s.skv) as u64);
        let d = s.head_dim;
        let q = self.upload("tuning q", &[s.sq, s.heads * d], &rng.vec(s.sq * s.heads * d, 1.0))?;
        let k = self.upload("tuning k", &[s.skv, s.kv_heads * d], &rng.vec(s.skv * s.kv_heads * d, 1.0))?;
        let v = self.upload("tuning v", &[s.skv, s.kv_heads * d], &rng.vec(s.skv * s.kv_heads * d, 1.0))?;
        let record = |rec: &mut crate::graph::Recorder, kernel: AttentionKernel, o: &Tensor| -> Result<()> {
            let a = crate::kernels::Attention {
                heads: s.heads,
                kv_heads: s.kv_heads,
                head_dim: d,
                scale: 1.0 / (d as f32).sqrt(),
                mask: crate::kernels::Mask {
                    causal: s.causal.then_some(s.skv.saturating_sub(s.sq)),
                    ..Default::default()
                },
                prep: None,
            };
            crate::kernels::record_attention_on(rec, &a, &q, &k, &v, o, kernel)
        };
        pick(self, &candidates, fixed, &record, &[s.sq, s.heads * d])
    }
}

/// The identity a cache file belongs to: the adapter, its driver, the backend, this engine's
/// version and a fingerprint of its kernels (a changed shader is another build).
pub(crate) fn identity(info: &wgpu::AdapterInfo, caps_note: &str) -> String {
    let kernels = crate::shader::SOURCES.iter().fold(0u64, |h, (name, src)| {
        h ^ fnv(name.as_bytes()).rotate_left(17) ^ fnv(src.as_bytes()).wrapping_mul(0x9e3779b97f4a7c15)
    });
    let one_line = |s: &str| s.replace(['\n', '\r'], " ");
    format!(
        "adapter {} (vendor {:#06x}, device {:#06x}, {:?}, {:?})\ndriver {} / {}\nengine {} kernels {kernels:016x}\n\
         features {caps_note}\n",
        one_line(&info.name),
        info.vendor,
        info.device,
        info.device_type,
        info.backend,
        one_line(&info.driver),
        one_line(&info.driver_info),
        env!("CARGO_PKG_VERSION"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tuner() -> Tuner {
        Tuner { identity: "adapter x\n".into(), mode: Autotune::On, ..Tuner::default() }
    }

    #[test]
    fn entries_round_trip_through_the_text() {
        let mut t = tuner();
        let g = GemmShape { m: 41, n: 768, k: 1536, wdt: DType::BF16, glu: true, batches: 1, half_ok: true };
        let timings = vec![
            Timing { kernel: "register".into(), result: Ok(12.5) },
            Timing { kernel: "coop16".into(), result: Err("x".into()) },
        ];
        t.gemms.choices.insert(g, Choice { kernel: GemmKernel::Register, timings: timings.clone(), cached: false });
        let a = AttentionShape { sq: 41, skv: 256, heads: 12, kv_heads: 12, head_dim: 64, causal: false };
        t.attention
            .choices
            .insert(a, Choice { kernel: AttentionKernel::Flash { split: 4 }, timings: vec![], cached: false });
        let text = t.text();
        let dir = std::env::temp_dir().join(format!("wt-tuner-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("k.txt");
        std::fs::write(&file, &text).unwrap();
        let mut u = tuner();
        u.load(&file).unwrap();
        assert_eq!(u.gemms.choices[&g].kernel, GemmKernel::Register);
        assert!(u.gemms.choices[&g].cached);
        assert_eq!(u.gemms.choices[&g].timings[0], timings[0]);
        assert!(u.gemms.choices[&g].timings[1].result.is_err());
        assert_eq!(u.attention.choices[&a].kernel, AttentionKernel::Flash { split: 4 });
        // Another identity, a malformed line, a foreign file: refused with a reason.
        let mut other = Tuner { identity: "adapter y\n".into(), ..tuner() };
        assert!(other.load(&file).unwrap_err().contains("another adapter"));
        std::fs::write(&file, text.replace("-> register", "-> warp")).unwrap();
        let mut bad = tuner();
        assert!(bad.load(&file).unwrap_err().contains("malformed"));
        assert!(bad.gemms.choices.is_empty() && bad.attention.choices.is_empty(), "a bad file is not half loaded");
        // An f16 path for a weight that f16 cannot hold is no valid line.
        std::fs::write(&file, text.replace("half=1 -> register", "half=0 -> simt16")).unwrap();
        assert!(tuner().load(&file).unwrap_err().contains("malformed"));
        std::fs::write(&file, "hello").unwrap();
        assert!(tuner().load(&file).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn deviation_is_relative_and_catches_nan() {
        assert_eq!(deviation(&[2.0, -4.0], &[2.0, -4.0]), 0.0);
        assert!((deviation(&[2.0, -4.0], &[2.0, -3.96]) - 0.01).abs() < 1e-6);
        assert_eq!(deviation(&[1.0], &[f32::NAN]), f64::INFINITY);
        assert_eq!(deviation(&[1.0, 2.0], &[1.0]), f64::INFINITY);
    }
}
