//! Writing safetensors files tensor by tensor, so multi-GB checkpoints (synthesized or converted)
//! never need to sit in memory at once. The header is computed up front from the shapes; data is
//! streamed in the same order. Files are written to a temporary file of a unique name beside the
//! destination ([`crate::files::TempFile`]) and linked into place when complete, only if nothing is
//! there: no existing file (the user's `X.partial` included) is ever truncated, replaced or deleted.

use crate::error::{LoadError, Result};
use crate::files::TempFile;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreDtype {
    F32,
    F16,
    BF16,
    /// Signed bytes (int8 weights), written as bytes only.
    I8,
    /// Unsigned bytes (packed int4 weights), written as bytes only.
    U8,
}

impl StoreDtype {
    pub fn name(self) -> &'static str {
        match self {
            StoreDtype::F32 => "F32",
            StoreDtype::F16 => "F16",
            StoreDtype::BF16 => "BF16",
            StoreDtype::I8 => "I8",
            StoreDtype::U8 => "U8",
        }
    }
    pub fn bytes(self) -> usize {
        match self {
            StoreDtype::F32 => 4,
            StoreDtype::F16 | StoreDtype::BF16 => 2,
            StoreDtype::I8 | StoreDtype::U8 => 1,
        }
    }
}

/// A tensor to be written: name, shape, dtype.
#[derive(Clone, Debug)]
pub struct Spec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: StoreDtype,
}

pub struct Writer {
    specs: Vec<Spec>,
    next: usize,
    out: std::io::BufWriter<std::fs::File>,
    /// Removed when dropped unless persisted by `finish`.
    temp: TempFile,
    tmp: PathBuf,
    path: PathBuf,
}

fn io(path: &Path, e: impl std::fmt::Display) -> LoadError {
    LoadError::Checkpoint(format!("{}: {e}", path.display()))
}

impl Writer {
    /// Start a file holding `specs` in this order.
    pub fn create(path: &Path, specs: Vec<Spec>, metadata: &[(&str, &str)]) -> Result<Writer> {
        let mut header = String::from("{");
        // Keys and values through serde_json, so quotes, newlines and control characters in
        // embedded files (tokenizer.json, configs) stay valid JSON.
        let esc = |s: &str| {
            let quoted = serde_json::to_string(s).expect("a string always serializes");
            quoted[1..quoted.len() - 1].to_string()
        };
        if !metadata.is_empty() {
            let m: Vec<String> = metadata.iter().map(|(k, v)| format!("\"{}\":\"{}\"", esc(k), esc(v))).collect();
            header.push_str(&format!("\"__metadata__\":{{{}}},", m.join(",")));
        }
        let mut offset = 0usize;
        let entries: Vec<String> = specs
            .iter()
            .map(|s| {
                let len = s.shape.iter().product::<usize>() * s.dtype.bytes();
                let shape: Vec<String> = s.shape.iter().map(|d| d.to_string()).collect();
                let e = format!(
                    "\"{}\":{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
                    esc(&s.name),
                    s.dtype.name(),
                    shape.join(","),
                    offset,
                    offset + len
                );
                offset += len;
                e
            })
            .collect();
        header.push_str(&entries.join(","));
        header.push('}');
        while header.len() % 8 != 0 {
            header.push(' ');
        }
        if std::fs::symlink_metadata(path).is_ok() {
            return Err(io(path, "already exists; nothing is overwritten (remove it or write elsewhere)"));
        }
        let (temp, file) =
            TempFile::beside(path).map_err(|e| io(path, format!("cannot create a file beside it ({e})")))?;
        let tmp = temp.path().to_path_buf();
        let mut out = std::io::BufWriter::with_capacity(1 << 22, file);
        out.write_all(&(header.len() as u64).to_le_bytes()).map_err(|e| io(&tmp, e))?;
        out.write_all(header.as_bytes()).map_err(|e| io(&tmp, e))?;
        Ok(Writer { specs, next: 0, out, temp, tmp, path: path.to_path_buf() })
    }

    /// The next tensor's spec, if any remain.
    pub fn peek(&self) -> Option<&Spec> {
        self.specs.get(self.next)
    }

    /// Write the next tensor from f32 values (converted to its dtype, round to nearest even).
    pub fn write_next(&mut self, values: &[f32]) -> Result<()> {
        let spec = self.specs.get(self.next).ok_or_else(|| io(&self.tmp, "more tensors written than declared"))?;
        let n: usize = spec.shape.iter().product();
        if values.len() != n {
            return Err(io(&self.tmp, format!("tensor `{}` needs {n} values, got {}", spec.name, values.len())));
        }
        let mut buf = Vec::with_capacity(n * spec.dtype.bytes());
        match spec.dtype {
            StoreDtype::F32 => values.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes())),
            StoreDtype::F16 => {
                values.iter().for_each(|v| buf.extend_from_slice(&half::f16::from_f32(*v).to_le_bytes()))
            }
            StoreDtype::BF16 => {
                values.iter().for_each(|v| buf.extend_from_slice(&half::bf16::from_f32(*v).to_le_bytes()))
            }
            StoreDtype::I8 | StoreDtype::U8 => {
                return Err(io(&self.tmp, format!("tensor `{}` holds integers: write its bytes", spec.name)))
            }
        }
        self.out.write_all(&buf).map_err(|e| io(&self.tmp, e))?;
        self.next += 1;
        Ok(())
    }

    /// Write the next tensor from bytes already in its dtype (little-endian, row-major).
    pub fn write_next_bytes(&mut self, bytes: &[u8]) -> Result<()> {
        let spec = self.specs.get(self.next).ok_or_else(|| io(&self.tmp, "more tensors written than declared"))?;
        let len = spec.shape.iter().product::<usize>() * spec.dtype.bytes();
        if bytes.len() != len {
            return Err(io(&self.tmp, format!("tensor `{}` needs {len} bytes, got {}", spec.name, bytes.len())));
        }
        self.out.write_all(bytes).map_err(|e| io(&self.tmp, e))?;
        self.next += 1;
        Ok(())
    }

    /// Finish: every declared tensor must have been written; then the file appears at its path
    /// (refused if something appeared there meanwhile). On any error the temporary file goes.
    pub fn finish(mut self) -> Result<()> {
        if self.next != self.specs.len() {
            return Err(io(&self.path, format!("only {} of {} tensors written", self.next, self.specs.len())));
        }
        self.out.flush().map_err(|e| io(&self.tmp, e))?;
        self.out.get_ref().sync_all().map_err(|e| io(&self.tmp, e))?;
        let Writer { out, temp, path, .. } = self;
        drop(out);
        temp.persist_new(&path).map_err(|e| io(&path, e))
    }
}
