//! A policy package, whichever way it is stored:
//! * a **source package**: a folder in the source layout of docs/REFERENCE.md §12.1 (the Hugging Face Qwen3-VL
//!   files, `policy_config.json`, `policy.safetensors`, optional `dataset_statistics.json`);
//! * a **converted policy**: one safetensors file written by `worldtokens convert`, holding every
//!   tensor in the storage dtype the kernels read and the package's text files in its header
//!   metadata (`worldtokens.file.<name>`), so loading is a memory map and nothing else.
//!
//! Either way the result is the same [`Package`]: parsed configs, tokenizer, statistics and the
//! memory-mapped weights, with the VLM and the policy tensors under their source key names.

use crate::error::{LoadError, Result};
use crate::policy::{ActionStatistics, PolicyConfig};
use crate::{files, limits};
use crate::{Checkpoint, PreprocessConfig, Qwen3VlConfig, Tokenizer};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The metadata key that marks a converted policy, and its value.
pub const FORMAT_KEY: &str = "worldtokens.format";
pub const FORMAT: &str = "worldtokens-policy/1";
/// The metadata key holding the storage dtype of the matrices (`bf16`, `f16`, `f32`).
pub const DTYPE_KEY: &str = "worldtokens.dtype";
/// The quantization of a converted file's weight matrices (`int8`, `int4-g128`, …), absent when
/// none; and the patterns of the matrices it kept in the `DTYPE_KEY` dtype (a JSON list).
pub const QUANT_KEY: &str = "worldtokens.quantization";
pub const QUANT_KEEP_KEY: &str = "worldtokens.quantization.keep";
/// The suffix of a quantized matrix's scales: `<key>_scale` beside `<key>`.
pub const SCALE_SUFFIX: &str = "_scale";
/// Prefix of the metadata keys holding the package's text files.
pub const FILE_PREFIX: &str = "worldtokens.file.";

/// What synthesized packages write into their `policy_config.json` (and weight-file metadata), so
/// every tool can say the weights are random.
pub const RANDOM_WEIGHTS: &str = "random weights (synthetic";

/// The package's text files, by name, as a converter copies them.
pub const TEXT_FILES: [&str; 5] =
    ["config.json", "policy_config.json", "tokenizer.json", "preprocessor_config.json", "chat_template.json"];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PackageFormat {
    Source,
    Converted,
}

pub struct Package {
    pub path: PathBuf,
    pub format: PackageFormat,
    pub policy: PolicyConfig,
    pub vlm: Qwen3VlConfig,
    pub preprocess: PreprocessConfig,
    pub tokenizer: Tokenizer,
    pub statistics: Option<ActionStatistics>,
    /// `model.visual.*`, `model.language_model.*`.
    pub vlm_weights: Arc<Checkpoint>,
    /// `world_adapter.*`, `action_model.*` (the same mapping as `vlm_weights` when converted).
    pub policy_weights: Arc<Checkpoint>,
    /// The matrices' storage dtype recorded by the converter (`None` for a source package).
    pub stored_dtype: Option<String>,
    /// The text files as read (name, contents), for converters and `inspect`.
    pub files: Vec<(String, String)>,
    /// Things a user should know about this package (tools print them).
    pub notes: Vec<String>,
}

fn config_err(file: &str, e: LoadError) -> LoadError {
    match e {
        LoadError::Config(m) => LoadError::Config(format!("{file}: {m}")),
        other => other,
    }
}

impl Package {
    /// The files holding the weights (one, for a converted policy).
    pub fn weight_files(&self) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> =
            self.vlm_weights.paths().into_iter().chain(self.policy_weights.paths()).map(Path::to_path_buf).collect();
        files.sort();
        files.dedup();
        files
    }

    /// Whether the package was synthesized (`worldtokens synth`): its weights are random.
    pub fn random_weights(&self) -> bool {
        self.files.iter().any(|(_, t)| t.contains(RANDOM_WEIGHTS))
    }

    /// Open a source folder or a converted file.
    pub fn open(path: &Path) -> Result<Package> {
        if !path.exists() {
            return Err(LoadError::Config(format!(
                "{} does not exist; pass a policy folder (the layout of docs/REFERENCE.md §12.1) or a file written by `worldtokens convert`",
                path.display()
            )));
        }
        if path.is_dir() {
            return Package::open_source(path);
        }
        let ck = Arc::new(Checkpoint::open(path)?);
        if ck.metadata(FORMAT_KEY) != Some(FORMAT) {
            return Err(LoadError::Config(format!(
                "{} is a safetensors file but not a converted worldtokens policy (no `{FORMAT_KEY}` = `{FORMAT}` \
                 in its metadata); if it is a starVLA framework checkpoint, convert it first: \
                 worldtokens convert {} --out policy.wt.safetensors",
                path.display(),
                path.display()
            )));
        }
        let files = embedded_files(&ck);
        let stored_dtype = ck.metadata(DTYPE_KEY).map(str::to_string);
        Package::assemble(path, PackageFormat::Converted, files, ck.clone(), ck, stored_dtype)
    }

    fn open_source(dir: &Path) -> Result<Package> {
        let files = read_text_files(dir)?;
        let (mut vlm, mut heads) = source_weights(dir)?;
        // Nothing has checked a source package's values yet (convert checks what it writes).
        vlm.check_finite();
        heads.check_finite();
        Package::assemble(dir, PackageFormat::Source, files, Arc::new(vlm), Arc::new(heads), None)
    }

    fn assemble(
        path: &Path,
        format: PackageFormat,
        files: Vec<(String, String)>,
        vlm_weights: Arc<Checkpoint>,
        policy_weights: Arc<Checkpoint>,
        stored_dtype: Option<String>,
    ) -> Result<Package> {
        let label = match format {
            PackageFormat::Source => path.display().to_string(),
            PackageFormat::Converted => format!("{} (converted)", path.display()),
        };
        let Configs { policy, vlm, preprocess, tokenizer, statistics, files } = Configs::parse(&label, files)?;
        let mut notes = Vec::new();
        if statistics.is_none() {
            notes.push(format!(
                "{label}: no statistics file ({}): the actions are returned normalized, in [-1, 1], not in robot \
                 units; add the dataset's statistics to un-normalize them",
                policy.statistics_file
            ));
        }
        if files.iter().any(|(n, _)| n == "chat_template.json") {
            notes.push(format!(
                "{label}: chat_template.json is kept but not interpreted; the prompt is the built-in Qwen3-VL \
                 Instruct layout (docs/REFERENCE.md §4.1)"
            ));
        }
        Ok(Package {
            path: path.to_path_buf(),
            format,
            policy,
            vlm,
            preprocess,
            tokenizer,
            statistics,
            vlm_weights,
            policy_weights,
            stored_dtype,
            files,
            notes,
        })
    }
}

/// Read `files` once, front to back, through a 16 MiB buffer: the yardstick load times are
/// compared against. Returns the bytes read.
pub fn read_through(files: &[PathBuf]) -> Result<u64> {
    use std::io::Read;
    let mut buf = vec![0u8; 16 << 20];
    let mut total = 0u64;
    for f in files {
        let fail = |e: std::io::Error| LoadError::Checkpoint(format!("cannot read {}: {e}", f.display()));
        let mut file = std::fs::File::open(f).map_err(fail)?;
        loop {
            let n = file.read(&mut buf).map_err(fail)?;
            if n == 0 {
                break;
            }
            total += n as u64;
        }
    }
    Ok(total)
}

/// The text files a converted policy carries in its header metadata (empty for other files).
pub fn embedded_files(ck: &Checkpoint) -> Vec<(String, String)> {
    ck.metadata_keys()
        .iter()
        .filter_map(|k| Some((k.strip_prefix(FILE_PREFIX)?.to_string(), ck.metadata(k)?.to_string())))
        .collect()
}

/// A source folder's two weight sets: the Hugging Face Qwen3-VL checkpoint and `policy.safetensors`.
pub fn source_weights(dir: &Path) -> Result<(Checkpoint, Checkpoint)> {
    let vlm = Checkpoint::open(dir)?;
    let named = dir.join("policy.safetensors");
    // Confined to the folder like every file a package names (a symlink out of it is refused).
    let policy_file = files::package_file(dir, "policy.safetensors")
        .map_err(|m| LoadError::Checkpoint(format!("{}: the package {m}", named.display())))?
        .ok_or_else(|| {
            LoadError::Checkpoint(format!(
                "{} not found: a policy package keeps the adapter and head weights (world_adapter.*, action_model.*) there",
                named.display()
            ))
        })?;
    Ok((vlm, Checkpoint::open(&policy_file)?))
}

/// The package's text files of a folder: the known ones, plus the statistics file the policy
/// config names. Absent optional files are simply not listed. Each must be a regular file inside
/// the folder (symlinks resolved; see [`crate::files::package_file`]) of at most
/// [`limits::MAX_TEXT_FILE_BYTES`].
pub fn read_text_files(dir: &Path) -> Result<Vec<(String, String)>> {
    let read = |name: &str| -> Result<Option<String>> {
        let at = |m: String| LoadError::Config(format!("{}: {m}", dir.join(name).display()));
        let Some(file) = files::package_file(dir, name).map_err(|m| at(format!("the package {m}")))? else {
            return Ok(None);
        };
        let text = files::read_text(&file, limits::MAX_TEXT_FILE_BYTES).map_err(|e| at(format!("cannot read: {e}")))?;
        Ok(Some(text))
    };
    let mut files = Vec::new();
    for name in TEXT_FILES {
        if let Some(text) = read(name)? {
            files.push((name.to_string(), text));
        }
    }
    if let Some((_, text)) = files.iter().find(|(n, _)| n == "policy_config.json") {
        let cfg = PolicyConfig::parse(text)
            .map_err(|e| config_err(&dir.join("policy_config.json").display().to_string(), e))?;
        let stats = read(&cfg.statistics_file).map_err(|e| match e {
            LoadError::Config(m) => LoadError::Config(format!("{m} (policy_config.json action_normalization.stats)")),
            other => other,
        })?;
        if let Some(text) = stats {
            files.push((cfg.statistics_file.clone(), text));
        }
    }
    Ok(files)
}

/// Everything in a package except the weights, parsed and validated.
pub struct Configs {
    pub policy: PolicyConfig,
    pub vlm: Qwen3VlConfig,
    pub preprocess: PreprocessConfig,
    pub tokenizer: Tokenizer,
    pub statistics: Option<ActionStatistics>,
    pub files: Vec<(String, String)>,
}

impl Configs {
    /// Parse the text files (name, contents); `label` says where they came from in messages.
    pub fn parse(label: &str, files: Vec<(String, String)>) -> Result<Configs> {
        let where_ = |name: &str| format!("{label}: {name}");
        let text = |name: &str| files.iter().find(|(n, _)| n == name).map(|(_, t)| t.as_str());
        let need = |name: &str, what: &str| {
            text(name).ok_or_else(|| LoadError::Config(format!("{} is missing: {what}", where_(name))))
        };
        let policy = PolicyConfig::parse(need("policy_config.json", "the policy's architecture and sizes")?)
            .map_err(|e| config_err(&where_("policy_config.json"), e))?;
        let vlm = Qwen3VlConfig::parse(need("config.json", "the Hugging Face Qwen3-VL config")?)
            .map_err(|e| config_err(&where_("config.json"), e))?;
        let preprocess = match text("preprocessor_config.json") {
            Some(t) => PreprocessConfig::parse(t).map_err(|e| config_err(&where_("preprocessor_config.json"), e))?,
            None => PreprocessConfig::default(),
        };
        preprocess.check_against(&vlm.vision).map_err(|e| config_err(label, e))?;
        let tokenizer =
            Tokenizer::parse(need("tokenizer.json", "a policy needs the Qwen tokenizer")?).map_err(|e| match e {
                LoadError::Tokenizer(m) => LoadError::Tokenizer(format!("{}: {m}", where_("tokenizer.json"))),
                other => other,
            })?;
        let statistics = match text(&policy.statistics_file) {
            Some(t) => Some(
                ActionStatistics::parse(t, policy.statistics_dataset.as_deref(), policy.action_head.action_dim)
                    .map_err(|e| config_err(&where_(&policy.statistics_file), e))?,
            ),
            None if policy.statistics_named => {
                return Err(LoadError::Config(format!(
                    "{}: policy_config.json names the statistics file `{}` (action_normalization.stats) but the \
                     package has no such file; without it the actions would stay normalized. Add the file, or \
                     remove the field to run with normalized actions on purpose",
                    label, policy.statistics_file
                )))
            }
            None => None,
        };
        Ok(Configs { policy, vlm, preprocess, tokenizer, statistics, files })
    }
}
