//! Memory-mapped safetensors checkpoints: a single file, a folder with `model.safetensors`, or a
//! sharded folder with `model.safetensors.index.json`. Nothing is read until a tensor is asked
//! for, and a tensor's bytes are a slice of the mapping.

use crate::error::{LoadError, Result};
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A tensor's element type in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileDtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    /// Signed bytes: a quantized matrix's int8 values.
    I8,
    /// Unsigned bytes: a quantized matrix's packed int4 values.
    U8,
    Other,
}

impl FileDtype {
    fn of(d: Dtype) -> FileDtype {
        match d {
            Dtype::F64 => FileDtype::F64,
            Dtype::F32 => FileDtype::F32,
            Dtype::F16 => FileDtype::F16,
            Dtype::BF16 => FileDtype::BF16,
            Dtype::I64 => FileDtype::I64,
            Dtype::I8 => FileDtype::I8,
            Dtype::U8 => FileDtype::U8,
            _ => FileDtype::Other,
        }
    }
}

/// One tensor of a checkpoint, borrowed from the mapping.
#[derive(Clone, Copy, Debug)]
pub struct TensorData<'a> {
    pub name: &'a str,
    pub dtype: FileDtype,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

impl TensorData<'_> {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as f32 (f64, f32, f16 and bf16 files; f64 rounds). The host buffer is reserved
    /// first, so a tensor too large for the host's memory is an error, not an abort.
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        let b = self.bytes;
        let n = match self.dtype {
            FileDtype::F64 => b.len() / 8,
            FileDtype::F32 => b.len() / 4,
            _ => b.len() / 2,
        };
        let mut out: Vec<f32> = Vec::new();
        if out.try_reserve_exact(n).is_err() {
            return Err(LoadError::Checkpoint(format!(
                "tensor `{}` ({n} values) does not fit in host memory as f32",
                self.name
            )));
        }
        match self.dtype {
            FileDtype::F64 => {
                out.extend(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32))
            }
            FileDtype::F32 => out.extend(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))),
            FileDtype::F16 => out.extend(b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())),
            FileDtype::BF16 => out.extend(b.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())),
            FileDtype::I64 | FileDtype::I8 | FileDtype::U8 | FileDtype::Other => {
                return Err(LoadError::Checkpoint(format!(
                    "tensor `{}` is {:?}, not a floating-point tensor",
                    self.name, self.dtype
                )))
            }
        }
        Ok(out)
    }
}

struct Entry {
    file: usize,
    dtype: FileDtype,
    shape: Vec<usize>,
    /// Byte range in the file.
    range: (usize, usize),
}

struct Mapped {
    path: PathBuf,
    map: memmap2::Mmap,
    /// The header's `__metadata__` strings.
    metadata: HashMap<String, String>,
}

/// The tensors of one or more safetensors files.
pub struct Checkpoint {
    files: Vec<Mapped>,
    tensors: HashMap<String, Entry>,
    /// Refuse non-finite values in [`Checkpoint::require`] (source packages; see
    /// [`Checkpoint::check_finite`]).
    finite: bool,
}

/// The position of the first NaN or infinity among the elements, read straight from the bytes
/// (no copy of multi-GB tensors; `None` for integer dtypes). The one finite check: `convert`
/// applies it to every tensor it writes, source packages at load ([`Checkpoint::check_finite`]).
pub fn first_non_finite(dtype: FileDtype, bytes: &[u8]) -> Option<usize> {
    // Blocks are tested with a branch-free fold (which vectorizes), then searched when one fails.
    fn scan<const N: usize>(bytes: &[u8], bad: impl Fn(&[u8]) -> bool) -> Option<usize> {
        const BLOCK: usize = 4096;
        let block = bytes.chunks(BLOCK * N).position(|b| b.chunks_exact(N).fold(false, |acc, c| acc | bad(c)))?;
        let start = block * BLOCK;
        let at = bytes[start * N..].chunks_exact(N).position(bad)?;
        Some(start + at)
    }
    match dtype {
        FileDtype::F64 => scan::<8>(bytes, |c| {
            u64::from_le_bytes(c.try_into().expect("8 bytes")) & 0x7ff0_0000_0000_0000 == 0x7ff0_0000_0000_0000
        }),
        FileDtype::F32 => {
            scan::<4>(bytes, |c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & 0x7f80_0000 == 0x7f80_0000)
        }
        FileDtype::F16 => scan::<2>(bytes, |c| u16::from_le_bytes([c[0], c[1]]) & 0x7c00 == 0x7c00),
        FileDtype::BF16 => scan::<2>(bytes, |c| u16::from_le_bytes([c[0], c[1]]) & 0x7f80 == 0x7f80),
        FileDtype::I64 | FileDtype::I8 | FileDtype::U8 | FileDtype::Other => None,
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> LoadError {
    LoadError::Checkpoint(format!("{}: {e}", path.display()))
}

impl Checkpoint {
    /// Open `path`: a `.safetensors` file, or a folder holding `model.safetensors.index.json`
    /// (sharded) or `model.safetensors`.
    pub fn open(path: &Path) -> Result<Checkpoint> {
        if path.is_file() {
            return Checkpoint::open_files(&[path.to_path_buf()]);
        }
        let index = path.join("model.safetensors.index.json");
        if std::fs::symlink_metadata(&index).is_ok() {
            let text =
                crate::files::read_text(&index, crate::limits::MAX_TEXT_FILE_BYTES).map_err(|e| io(&index, e))?;
            let json: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| io(&index, format!("not valid JSON: {e}")))?;
            let map = json
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| io(&index, "has no `weight_map` object"))?;
            let mut shards = Vec::new();
            for (tensor, v) in map {
                let shard =
                    v.as_str().ok_or_else(|| io(&index, format!("`weight_map.{tensor}` is not a file name")))?;
                shards.push(shard);
            }
            shards.sort_unstable();
            shards.dedup();
            if shards.len() > crate::limits::MAX_SHARDS {
                return Err(io(
                    &index,
                    format!("names {} shard files, over the limit of {}", shards.len(), crate::limits::MAX_SHARDS),
                ));
            }
            let mut files = Vec::with_capacity(shards.len());
            for shard in shards {
                let file = crate::files::package_file(path, shard).map_err(|m| io(&index, m))?.ok_or_else(|| {
                    io(&index, format!("names the shard `{shard}`, which is not in {}", path.display()))
                })?;
                files.push(file);
            }
            return Checkpoint::open_files(&files);
        }
        // The single file is confined to the folder like a shard (a symlink out of it is refused).
        if let Some(single) = crate::files::package_file(path, "model.safetensors")
            .map_err(|m| io(&path.join("model.safetensors"), format!("the package {m}")))?
        {
            return Checkpoint::open_files(&[single]);
        }
        Err(LoadError::Checkpoint(format!(
            "{}: no model.safetensors or model.safetensors.index.json found",
            path.display()
        )))
    }

    /// Open these safetensors files as one checkpoint; a tensor name in two files is an error.
    pub fn open_files(paths: &[PathBuf]) -> Result<Checkpoint> {
        let mut files = Vec::new();
        let mut tensors = HashMap::new();
        for path in paths {
            let (file, _) = crate::files::open_regular(path).map_err(|e| io(path, e))?;
            // SAFETY: the mapping is read-only; a checkpoint modified while in use is the user's
            // error and at worst yields wrong values, as with any reader of a changing file.
            let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| io(path, e))?;
            // Weights are read front to back once at load: ask for aggressive read-ahead.
            #[cfg(unix)]
            let _ = map.advise(memmap2::Advice::Sequential);
            let (header, meta) = safetensors::SafeTensors::read_metadata(&map)
                .map_err(|e| io(path, format!("not a valid safetensors file ({e:?})")))?;
            let base = 8 + header;
            for (name, info) in meta.tensors() {
                let (a, b) = info.data_offsets;
                let entry = Entry {
                    file: files.len(),
                    dtype: FileDtype::of(info.dtype),
                    shape: info.shape.clone(),
                    range: (base + a, base + b),
                };
                if tensors.insert(name.clone(), entry).is_some() {
                    return Err(io(path, format!("tensor `{name}` is also in another shard")));
                }
            }
            let metadata = meta.metadata().clone().unwrap_or_default();
            files.push(Mapped { path: path.clone(), map, metadata });
        }
        Ok(Checkpoint { files, tensors, finite: false })
    }

    /// From now on [`Checkpoint::require`] (what the models load through) refuses a tensor holding
    /// a NaN or infinity, naming the key and the element. For the weights of source packages, which
    /// nothing has checked before (a converted file was checked by `convert`): the scan reads each
    /// tensor once more, from the page cache the upload has just filled.
    pub fn check_finite(&mut self) {
        self.finite = true;
    }

    /// Every tensor name, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// A `__metadata__` string of the (first) file that has it.
    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.files.iter().find_map(|f| f.metadata.get(key).map(String::as_str))
    }

    /// Every `__metadata__` key, sorted.
    pub fn metadata_keys(&self) -> Vec<String> {
        let mut v: Vec<String> = self.files.iter().flat_map(|f| f.metadata.keys().cloned()).collect();
        v.sort();
        v.dedup();
        v
    }

    /// Total bytes of tensor data.
    pub fn data_bytes(&self) -> usize {
        self.tensors.values().map(|e| e.range.1 - e.range.0).sum()
    }

    /// The files behind this checkpoint.
    pub fn paths(&self) -> Vec<&Path> {
        self.files.iter().map(|f| f.path.as_path()).collect()
    }

    /// The file a tensor lives in.
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.tensors.get(name).map(|e| self.files[e.file].path.as_path())
    }

    /// A tensor, if present.
    pub fn get(&self, name: &str) -> Option<TensorData<'_>> {
        let (key, e) = self.tensors.get_key_value(name)?;
        Some(TensorData {
            name: key,
            dtype: e.dtype,
            shape: &e.shape,
            bytes: &self.files[e.file].map[e.range.0..e.range.1],
        })
    }

    /// A tensor that must exist with this shape; the error names the key and both shapes.
    pub fn require(&self, name: &str, shape: &[usize]) -> Result<TensorData<'_>> {
        let t = self
            .get(name)
            .ok_or_else(|| LoadError::Checkpoint(format!("missing tensor `{name}` (expected shape {shape:?})")))?;
        if t.shape != shape {
            return Err(LoadError::Checkpoint(format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape)));
        }
        if self.finite {
            if let Some(i) = first_non_finite(t.dtype, t.bytes) {
                let file = self.file_of(name).map(|p| p.display().to_string()).unwrap_or_default();
                return Err(LoadError::Checkpoint(format!(
                    "{file}: tensor `{name}` has a non-finite value (NaN or infinity) at element {i}; the \
                     checkpoint is corrupt or was saved from a diverged run"
                )));
            }
        }
        Ok(t)
    }
}
