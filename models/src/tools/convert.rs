//! Offline conversion of a policy to the engine's own format (`worldtokens convert`): one
//! safetensors file with every tensor the engine reads, already in the dtype its kernels read
//! (weight matrices and the token table in the chosen dtype; norm weights, biases and the learned
//! query / token tables in f32, which is what they are uploaded as), and the package's text files
//! in the header metadata. Loading it is a memory map with no per-tensor conversion.
//!
//! Sources: a source package folder (docs/REFERENCE.md §12.1), a starVLA-style framework checkpoint
//! (`qwen_vl_interface.model.*` + `action_model.*` + `world_adapter.*`, as `.safetensors` or as a
//! PyTorch `.pt` archive, read without Python) with its configs in a folder, or an already
//! converted file (to change its dtype). Every tensor the configs call for is checked (present,
//! shape, floating dtype, finite); everything else is dropped and reported.

use super::presets::package_manifest;
use crate::error::{ModelError, Result};
pub use crate::layers::Placement;
use crate::layers::Quantization;
use crate::layers::WeightSpec;
use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use worldtokens_engine::quant::{quantize, scales_per_row};
use worldtokens_engine::DType;
use worldtokens_loader::checkpoint::first_non_finite;
use worldtokens_loader::package::{
    embedded_files, read_text_files, source_weights, Configs, DTYPE_KEY, FILE_PREFIX, FORMAT, FORMAT_KEY, SCALE_SUFFIX,
};
use worldtokens_loader::pt::{PtArchive, PtDtype};
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};
use worldtokens_loader::{Architecture, Checkpoint, FileDtype, Package, TensorData};

/// The prefix of the VLM's keys in a starVLA framework checkpoint.
const FRAMEWORK_VLM: &str = "qwen_vl_interface.model.";

/// What a conversion did.
#[derive(Debug)]
pub struct Report {
    pub out: PathBuf,
    /// What the source was, in words.
    pub source: String,
    pub kept: usize,
    /// Tensors in the source the engine does not use, with the reason.
    pub dropped: Vec<(String, &'static str)>,
    pub bytes: usize,
    /// With a quantization plan: the matrices written as integers, and those it left in the
    /// 16-bit dtype, with the reason.
    pub quantized: usize,
    pub unquantized: Vec<(String, String)>,
}

/// How one declared tensor is written: as one tensor, or as a quantized matrix's integers and
/// scales (two tensors).
#[derive(Clone, Debug)]
enum Planned {
    Plain(Spec),
    Quantized { data: Spec, scales: Spec, format: DType },
}

impl Planned {
    fn specs(&self) -> Vec<Spec> {
        match self {
            Planned::Plain(s) => vec![s.clone()],
            Planned::Quantized { data, scales, .. } => vec![data.clone(), scales.clone()],
        }
    }

    fn bytes(&self) -> usize {
        self.specs().iter().map(|s| s.shape.iter().product::<usize>() * s.dtype.bytes()).sum()
    }

    fn name(&self) -> &str {
        match self {
            Planned::Plain(s) | Planned::Quantized { data: s, .. } => &s.name,
        }
    }
}

/// The source's element type, as far as conversion cares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Elem {
    F64,
    F32,
    F16,
    BF16,
    Other(&'static str),
}

enum Tensors {
    Safetensors(Vec<Checkpoint>),
    Pt(PtArchive),
}

struct Source {
    tensors: Tensors,
    /// Source key → engine key (framework checkpoints nest the VLM under a prefix).
    rename: bool,
    what: String,
}

impl Source {
    fn engine_name(&self, key: &str) -> String {
        match (self.rename, key.strip_prefix(FRAMEWORK_VLM)) {
            (true, Some(rest)) => rest.to_string(),
            _ => key.to_string(),
        }
    }

    /// (source key, engine key) of every tensor.
    fn names(&self) -> Vec<(String, String)> {
        let keys: Vec<String> = match &self.tensors {
            Tensors::Safetensors(cks) => cks.iter().flat_map(|c| c.names().into_iter().map(str::to_string)).collect(),
            Tensors::Pt(a) => a.tensors().iter().map(|t| t.name.clone()).collect(),
        };
        keys.into_iter().map(|k| (self.engine_name(&k), k)).map(|(e, k)| (k, e)).collect()
    }

    /// A listed tensor's element type and shape, without touching its bytes.
    fn meta(&self, key: &str) -> Option<(Elem, Vec<usize>)> {
        match &self.tensors {
            Tensors::Safetensors(cks) => cks.iter().find_map(|c| c.get(key)).map(|t| {
                let elem = match t.dtype {
                    FileDtype::F64 => Elem::F64,
                    FileDtype::F32 => Elem::F32,
                    FileDtype::F16 => Elem::F16,
                    FileDtype::BF16 => Elem::BF16,
                    FileDtype::I64 => Elem::Other("I64"),
                    FileDtype::I8 | FileDtype::U8 => {
                        Elem::Other("integers: the file is already quantized (convert from the 16-bit policy)")
                    }
                    FileDtype::Other => Elem::Other("a non-float dtype"),
                };
                (elem, t.shape.to_vec())
            }),
            Tensors::Pt(a) => a.get(key).map(|t| {
                let elem = match t.dtype {
                    PtDtype::F64 => Elem::F64,
                    PtDtype::F32 => Elem::F32,
                    PtDtype::F16 => Elem::F16,
                    PtDtype::BF16 => Elem::BF16,
                    other => Elem::Other(other.name()),
                };
                (elem, t.shape.clone())
            }),
        }
    }

    /// A listed tensor's bytes (row-major; gathered once for a non-contiguous `.pt` tensor).
    fn bytes(&self, key: &str) -> Result<Cow<'_, [u8]>> {
        match &self.tensors {
            Tensors::Safetensors(cks) => {
                Ok(Cow::Borrowed(cks.iter().find_map(|c| c.get(key)).expect("a listed name").bytes))
            }
            Tensors::Pt(a) => Ok(a.data(a.get(key).expect("a listed name"))?),
        }
    }
}

fn bad(m: String) -> ModelError {
    ModelError::Input(m)
}

/// Open `src` and find its configs (`configs` for framework checkpoints: default the file's folder,
/// then its parent, where starVLA keeps the run's files).
fn open_source(src: &Path, configs: Option<&Path>) -> Result<(Source, Vec<(String, String)>)> {
    if !src.exists() {
        return Err(bad(format!("{} does not exist", src.display())));
    }
    if src.is_dir() {
        let files = read_text_files(configs.unwrap_or(src))?;
        let (vlm, heads) = source_weights(src)?;
        let cks = vec![vlm, heads];
        let what = format!("source package {}", src.display());
        return Ok((Source { tensors: Tensors::Safetensors(cks), rename: false, what }, files));
    }
    let is_pt = matches!(src.extension().and_then(|e| e.to_str()), Some("pt" | "pth" | "bin"));
    let tensors = if is_pt {
        Tensors::Pt(PtArchive::open(src)?)
    } else {
        let ck = Checkpoint::open(src)?;
        if ck.metadata(FORMAT_KEY) == Some(FORMAT) {
            // An already converted file: its own text files come along.
            let files = embedded_files(&ck);
            let what = format!("converted policy {}", src.display());
            return Ok((Source { tensors: Tensors::Safetensors(vec![ck]), rename: false, what }, files));
        }
        Tensors::Safetensors(vec![ck])
    };
    let folder = src.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let candidates: Vec<PathBuf> = match configs {
        Some(c) => vec![c.to_path_buf()],
        None => [Some(folder), folder.parent()].into_iter().flatten().map(Path::to_path_buf).collect(),
    };
    let dir = candidates.iter().find(|d| d.join("policy_config.json").is_file()).ok_or_else(|| {
        bad(format!(
            "{} is a framework checkpoint; its configs (policy_config.json, config.json, tokenizer.json, and \
             optionally preprocessor_config.json, dataset_statistics.json) were not found in {}; pass --configs DIR",
            src.display(),
            candidates.iter().map(|c| c.display().to_string()).collect::<Vec<_>>().join(" or ")
        ))
    })?;
    let files = read_text_files(dir)?;
    let kind = if is_pt { "PyTorch" } else { "safetensors" };
    let what = format!("{kind} framework checkpoint {} (configs from {})", src.display(), dir.display());
    Ok((Source { tensors, rename: true, what }, files))
}

/// Why a source tensor the engine does not read is dropped.
fn drop_reason(name: &str) -> &'static str {
    if name == "lm_head.weight" {
        "the language-model head (tied to the token embedding); a policy computes no logits"
    } else if name.starts_with("world_model.") || name.contains(".world_model.") {
        "training-only world-model branch"
    } else {
        "not part of the deployed policy"
    }
}

/// Which dtype a converted file stores a tensor in: matrices in the chosen dtype; f32 tensors in
/// f32 (what they are uploaded as); the host-side tables in their source dtype, because the
/// reference computes in it (the vision position table is resampled with rounding in its own
/// dtype) and the token table is only gathered row by row.
fn stored_dtype(placement: Placement, elem: Elem, dtype: StoreDtype) -> StoreDtype {
    match placement {
        Placement::Matrix => dtype,
        Placement::F32 => StoreDtype::F32,
        Placement::Host => match elem {
            Elem::F16 => StoreDtype::F16,
            Elem::BF16 => StoreDtype::BF16,
            _ => StoreDtype::F32,
        },
    }
}

/// The checkpoint reader's dtype for a source element type (`None` for non-float ones).
fn file_dtype(elem: Elem) -> Option<FileDtype> {
    match elem {
        Elem::F64 => Some(FileDtype::F64),
        Elem::F32 => Some(FileDtype::F32),
        Elem::F16 => Some(FileDtype::F16),
        Elem::BF16 => Some(FileDtype::BF16),
        Elem::Other(_) => None,
    }
}

/// Element `i` of the source, at full precision, for messages.
fn decode_one(elem: Elem, bytes: &[u8], i: usize) -> f64 {
    match elem {
        Elem::F64 => f64::from_le_bytes(bytes[8 * i..8 * i + 8].try_into().expect("8 bytes")),
        Elem::F32 | Elem::F16 | Elem::BF16 => {
            let n = match elem {
                Elem::F32 => 4,
                _ => 2,
            };
            decode(elem, &bytes[n * i..n * (i + 1)]).ok().and_then(|v| v.first().copied()).unwrap_or(f32::NAN) as f64
        }
        Elem::Other(_) => f64::NAN,
    }
}

/// The values as f32, through the checkpoint reader's own decoding.
fn decode(elem: Elem, bytes: &[u8]) -> Result<Vec<f32>> {
    let Some(dtype) = file_dtype(elem) else { return Ok(Vec::new()) };
    Ok(TensorData { name: "", dtype, shape: &[], bytes }.to_f32()?)
}

/// Convert `src` into the file `out` (written to `<out>.partial`, renamed when complete, so a
/// failure leaves nothing behind). `progress(done, total)` counts bytes written. With `quant`,
/// the matrices its rule selects are written as integers and scales (round to nearest,
/// `worldtokens_engine::quant`), the rest in `dtype`.
pub fn convert(
    src: &Path,
    configs: Option<&Path>,
    out: &Path,
    dtype: StoreDtype,
    quant: Option<&Quantization>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Report> {
    if out.is_dir() {
        return Err(bad(format!(
            "--out {} is a folder; give a file name such as policy.wt.safetensors",
            out.display()
        )));
    }
    let (source, files) = open_source(src, configs)?;
    let cfg = Configs::parse(&source.what, files)?;
    let names = source.names();
    check_architecture(&cfg, &names, &source.what)?;
    let by_engine: HashMap<&str, &str> = names.iter().map(|(k, e)| (e.as_str(), k.as_str())).collect();
    let wanted = package_manifest(&cfg.vlm, &cfg.policy)?;
    if let Some(q) = quant {
        check_keeps(q, &wanted)?;
    }
    let planned = wanted.iter().map(|w| plan(&source, &by_engine, w, dtype, quant)).collect::<Result<Vec<_>>>()?;
    let quantized = planned.iter().filter(|p| matches!(p, Planned::Quantized { .. })).count();
    let unquantized: Vec<(String, String)> = match quant {
        None => Vec::new(),
        Some(q) => wanted
            .iter()
            .filter(|w| w.placement == Placement::Matrix)
            .filter_map(|w| {
                let (key, shape) = w.format_key();
                q.kept_because(key, shape).map(|why| (w.key.clone(), why))
            })
            .collect(),
    };
    let wanted_names: HashSet<&str> = wanted.iter().map(|t| t.key.as_str()).collect();
    let dropped: Vec<(String, &'static str)> = names
        .iter()
        .filter(|(_, e)| !wanted_names.contains(e.as_str()))
        .map(|(k, e)| (k.clone(), drop_reason(e)))
        .collect();

    let mut meta: Vec<(String, String)> = vec![
        (FORMAT_KEY.into(), FORMAT.into()),
        (DTYPE_KEY.into(), dtype.name().to_ascii_lowercase()),
        ("worldtokens.source".into(), source.what.clone()),
    ];
    meta.extend(quant.map(Quantization::metadata).unwrap_or_default());
    meta.extend(cfg.files.iter().map(|(n, t)| (format!("{FILE_PREFIX}{n}"), t.clone())));
    let meta_refs: Vec<(&str, &str)> = meta.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    let total: usize = planned.iter().map(Planned::bytes).sum();
    let specs: Vec<Spec> = planned.iter().flat_map(Planned::specs).collect();
    let mut w = Writer::create(out, specs, &meta_refs)?;
    let mut done = 0;
    for p in &planned {
        write_tensor(&mut w, &source, by_engine[p.name()], p)?;
        done += p.bytes();
        progress(done, total);
    }
    w.finish()?;
    Ok(Report {
        out: out.to_path_buf(),
        source: source.what,
        kept: planned.len(),
        dropped,
        bytes: total,
        quantized,
        unquantized,
    })
}

/// A keep pattern that matches a part of a fused buffer but not the buffer is refused: the buffer
/// decides its parts' format (`crate::layers::quantization`), so the part would be quantized.
fn check_keeps(q: &Quantization, wanted: &[WeightSpec]) -> Result<()> {
    for w in wanted {
        let (Some((label, shape)), Some(p)) = (&w.arena, q.keep_matching(&w.key)) else { continue };
        if q.format_of(label, shape).is_some() {
            return Err(bad(format!(
                "--keep {p} matches `{}`, which is stored with its siblings in the fused buffer `{label}`; keep the \
                 buffer (--keep '{label}') or none of it",
                w.key
            )));
        }
    }
    Ok(())
}

/// The architecture the config names must match the weights present (shapes cannot tell: the
/// adapter and the VLM are both 2048 wide in the full geometry).
fn check_architecture(cfg: &Configs, names: &[(String, String)], what: &str) -> Result<()> {
    let has_adapter = names.iter().any(|(_, e)| e.starts_with("world_adapter."));
    match (cfg.policy.architecture, has_adapter) {
        (Architecture::WorldTokens, false) => {
            Err(bad(format!("policy_config.json says world_tokens but {what} has no world_adapter.* weights")))
        }
        (Architecture::QwenGr00t, true) => {
            Err(bad(format!("policy_config.json says qwen_gr00t but {what} has world_adapter.* weights")))
        }
        _ => Ok(()),
    }
}

/// Check an opened package's weights against what its configs call for, without loading them:
/// the architecture (adapter weights present or not) and every declared tensor present, of its
/// declared shape and a floating dtype. What `inspect` runs so that it never calls a package valid
/// that would not load (the same checks as [`plan`] makes for `convert`).
pub fn check_weights(p: &Package) -> Result<()> {
    let names: Vec<(String, String)> = [&p.vlm_weights, &p.policy_weights]
        .iter()
        .flat_map(|ck| ck.names().into_iter().map(|n| (n.to_string(), n.to_string())))
        .collect();
    let what = p.path.display().to_string();
    let has_adapter = names.iter().any(|(_, e)| e.starts_with("world_adapter."));
    match (p.policy.architecture, has_adapter) {
        (Architecture::WorldTokens, false) => {
            return Err(bad(format!("policy_config.json says world_tokens but {what} has no world_adapter.* weights")))
        }
        (Architecture::QwenGr00t, true) => {
            return Err(bad(format!("policy_config.json says qwen_gr00t but {what} has world_adapter.* weights")))
        }
        _ => {}
    }
    for w in package_manifest(&p.vlm, &p.policy)? {
        let ck = if w.key.starts_with("model.") { &p.vlm_weights } else { &p.policy_weights };
        let t = ck.get(&w.key).ok_or_else(|| {
            bad(format!("{what}: missing tensor `{}` (the configs call for shape {:?})", w.key, w.shape))
        })?;
        if matches!(t.dtype, FileDtype::I8 | FileDtype::U8) && w.placement == Placement::Matrix {
            // A quantized matrix: int8 values as the shape, int4 two per byte, and its scales.
            let want = [w.shape[0], if t.dtype == FileDtype::I8 { w.shape[1] } else { w.shape[1] / 2 }];
            let scale = format!("{}{SCALE_SUFFIX}", w.key);
            if w.shape.len() != 2 || t.shape != want || !ck.contains(&scale) {
                return Err(bad(format!(
                    "{what}: quantized tensor `{}` is {:?} {:?}{}; the configs call for {:?} (int8 {:?}, int4 packed \
                     [{}, {}])",
                    w.key,
                    t.dtype,
                    t.shape,
                    if ck.contains(&scale) { String::new() } else { format!(" without `{scale}`") },
                    w.shape,
                    w.shape,
                    w.shape[0],
                    w.shape.get(1).map_or(0, |k| k / 2)
                )));
            }
            continue;
        }
        if t.shape != w.shape.as_slice() {
            return Err(bad(format!(
                "{what}: tensor `{}` has shape {:?} but the configs call for {:?}",
                w.key, t.shape, w.shape
            )));
        }
        if matches!(t.dtype, FileDtype::I64 | FileDtype::I8 | FileDtype::U8 | FileDtype::Other) {
            return Err(bad(format!("{what}: tensor `{}` is not a floating-point tensor", w.key)));
        }
    }
    Ok(())
}

/// How the declared tensor `w` will be written: found in the source under its engine name, with
/// the declared shape and a floating dtype, stored as its placement prescribes (a matrix the
/// quantization rule selects as integers and scales).
fn plan(
    source: &Source,
    by_engine: &HashMap<&str, &str>,
    w: &WeightSpec,
    dtype: StoreDtype,
    quant: Option<&Quantization>,
) -> Result<Planned> {
    let WeightSpec { key: name, shape, placement, .. } = w;
    let key = by_engine
        .get(name.as_str())
        .ok_or_else(|| bad(format!("{}: missing tensor `{name}` (expected shape {shape:?})", source.what)))?;
    let (elem, got) = source.meta(key).expect("listed names exist");
    // The dtype first: a quantized file's packed matrices also have other shapes.
    if let Elem::Other(d) = elem {
        return Err(bad(format!("{}: tensor `{key}` is {d}; weights must be f32, f16, bf16 or f64", source.what)));
    }
    if &got != shape {
        return Err(bad(format!("{}: tensor `{key}` has shape {got:?}, expected {shape:?}", source.what)));
    }
    let format = quant.filter(|_| *placement == Placement::Matrix).and_then(|q| {
        let (key, shape) = w.format_key();
        q.format_of(key, shape)
    });
    Ok(match format {
        None => Planned::Plain(Spec {
            name: name.clone(),
            shape: shape.clone(),
            dtype: stored_dtype(*placement, elem, dtype),
        }),
        Some(format) => {
            let (rows, cols) = (shape[0], shape[1]);
            let spr = scales_per_row(format, cols, name)?;
            let (data_dtype, data_cols) =
                if format == DType::Int8 { (StoreDtype::I8, cols) } else { (StoreDtype::U8, cols / 2) };
            let scale_shape = if format == DType::Int8 { vec![rows] } else { vec![rows, spr] };
            Planned::Quantized {
                data: Spec { name: name.clone(), shape: vec![rows, data_cols], dtype: data_dtype },
                scales: Spec { name: format!("{name}{SCALE_SUFFIX}"), shape: scale_shape, dtype: StoreDtype::F32 },
                format,
            }
        }
    })
}

/// Copy, narrow or quantize one tensor into the file; non-finite values and values that
/// overflow the target dtype are refused.
fn write_tensor(w: &mut Writer, source: &Source, key: &str, planned: &Planned) -> Result<()> {
    let (elem, _) = source.meta(key).expect("checked by plan");
    let bytes = source.bytes(key)?;
    if let Some(i) = file_dtype(elem).and_then(|d| first_non_finite(d, &bytes)) {
        return Err(bad(format!(
            "{}: tensor `{key}` has a non-finite value (NaN or infinity) at element {i}",
            source.what
        )));
    }
    let spec = match planned {
        Planned::Plain(spec) => spec,
        Planned::Quantized { data, format, .. } => {
            let (rows, cols) = (data.shape[0], data.shape[1] * if *format == DType::Int8 { 1 } else { 2 });
            let q = quantize(*format, &decode(elem, &bytes)?, rows, cols, key)?;
            w.write_next_bytes(&q.data)?;
            return Ok(w.write_next_bytes(&DType::F32.encode(&q.scales))?);
        }
    };
    let same = matches!(
        (elem, spec.dtype),
        (Elem::F32, StoreDtype::F32) | (Elem::F16, StoreDtype::F16) | (Elem::BF16, StoreDtype::BF16)
    );
    if same {
        return Ok(w.write_next_bytes(&bytes)?);
    }
    // Narrowing rounds to nearest even; a value that overflows the target dtype is refused (the
    // check above saw the source values, which may be finite where these are not).
    let values = decode(elem, &bytes)?;
    let overflows = |v: f32| match spec.dtype {
        StoreDtype::F32 | StoreDtype::I8 | StoreDtype::U8 => !v.is_finite(),
        StoreDtype::F16 => !half::f16::from_f32(v).is_finite(),
        StoreDtype::BF16 => !half::bf16::from_f32(v).is_finite(),
    };
    if let Some(i) = values.iter().position(|&v| overflows(v)) {
        return Err(bad(format!(
            "{}: tensor `{key}` element {i} ({}) overflows {}; convert with a wider --dtype",
            source.what,
            decode_one(elem, &bytes, i),
            spec.dtype.name().to_ascii_lowercase()
        )));
    }
    Ok(w.write_next(&values)?)
}
