//! The engine's kernel choices and the file that caches them (docs/DESIGN.md, "Tuning per
//! adapter"): per kind of shape a table of the kernel chosen and the measurement behind it, read
//! from and written to one small text file per adapter, driver and engine build. No device work
//! happens here: `crate::tuner` measures, the launchers ask.

use crate::tensor::DType;
use crate::tuning::{AttentionKernel, AttentionShape, Autotune, GemmKernel, GemmShape};
use std::collections::{HashMap, HashSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

impl Shape for GemmShape {
    type Kernel = GemmKernel;
    const OP: &'static str = "gemm";
    fn order(&self) -> impl Ord {
        (self.m, self.n, self.k, self.batches, self.glu, self.half_ok, self.wdt.name())
    }
    fn kernel_name(k: GemmKernel) -> String {
        k.name()
    }
    fn table(t: &mut Choices) -> &mut Table<Self> {
        &mut t.gemms
    }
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
    fn table(t: &mut Choices) -> &mut Table<Self> {
        &mut t.attention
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
    fn table(t: &mut Choices) -> &mut Table<Self>;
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

/// The engine's kernel choices: per kind of shape, and the cache file they live in.
#[derive(Debug, Default)]
pub(crate) struct Choices {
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

impl Choices {
    pub(crate) fn new(engine_identity: String, mode: Autotune, folder: Option<&Path>, can_measure: bool) -> Choices {
        let measure = can_measure && mode != Autotune::Off;
        let mut t = Choices { mode, measure, identity: engine_identity, ..Choices::default() };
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
        let mut staged = Choices { identity: self.identity.clone(), ..Choices::default() };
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

    /// The choice for `shape` made in this process or read from the cache, where `usable`
    /// accepts it (and unless the mode measures every shape again); noted as asked about.
    /// `Err(may_measure)` where there is none: whether a fresh measurement may be made.
    pub(crate) fn lookup<S: Shape>(
        &mut self,
        shape: S,
        usable: impl Fn(S::Kernel) -> bool,
    ) -> std::result::Result<S::Kernel, bool> {
        let force = self.mode == Autotune::Force;
        let measure = self.measure;
        let table = S::table(self);
        match table.choices.get(&shape).filter(|c| !(force && c.cached) && usable(c.kernel)) {
            Some(c) => {
                let kernel = c.kernel;
                table.asked.insert(shape);
                Ok(kernel)
            }
            None => Err(measure),
        }
    }

    /// Keep a fresh measurement's choice (asked about) and write the cache file.
    pub(crate) fn insert<S: Shape>(&mut self, shape: S, choice: Choice<S::Kernel>) {
        let table = S::table(self);
        table.choices.insert(shape, choice);
        table.asked.insert(shape);
        self.save();
    }

    /// What was chosen for every shape asked about in this process, and where it is cached.
    pub(crate) fn report(&self) -> TuningReport {
        let gemms = self.gemms.asked();
        let attention = self.attention.asked();
        TuningReport {
            mode: self.mode,
            file: self.file.clone(),
            note: self.note.clone(),
            measured: gemms.iter().filter(|(_, c)| !c.cached).count()
                + attention.iter().filter(|(_, c)| !c.cached).count(),
            gemms,
            attention,
            save_error: self.save_error.clone(),
        }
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

    fn tuner() -> Choices {
        Choices { identity: "adapter x\n".into(), mode: Autotune::On, ..Choices::default() }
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
        let mut other = Choices { identity: "adapter y\n".into(), ..tuner() };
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
}
