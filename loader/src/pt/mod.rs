//! PyTorch `.pt` checkpoints (what `torch.save` writes), read without Python and without running
//! anything from the file.
//!
//! # Format
//!
//! Since PyTorch 1.6 a `.pt` file is a zip archive whose entries are *stored* (not compressed) and
//! aligned to 64 bytes, all inside one folder (`<stem>/` of the path it was saved to, or `archive/`
//! when saved to a file object):
//!
//! * `<folder>/data.pkl`: a pickle (protocol 2 by default, `pickle_protocol=` picks another) of the
//!   saved object, usually an `OrderedDict` state dict. Each tensor in it is a call
//!   `torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad,
//!   backward_hooks[, metadata])`, and each storage a *persistent id*, the tuple
//!   `('storage', torch.FloatStorage (or a dtype), key, location, numel)`, that names its bytes;
//! * `<folder>/data/<key>`: the raw bytes of each storage, in the byte order of
//! * `<folder>/byteorder`: `little` or `big` (older files lack it and are little-endian);
//! * `<folder>/version`, `<folder>/.data/serialization_id`, ...: not needed here.
//!
//! The zip layer is read from the central directory (torch writes zero sizes and CRCs into the local
//! headers and puts the real ones in data descriptors); ZIP64 is supported because checkpoints of
//! more than 4 GiB are common. CRCs are not checked: that would read every byte at open, and the
//! bytes are read lazily, straight from a memory mapping.
//!
//! # Security model
//!
//! A pickle is a program for a small stack machine whose `GLOBAL` and `REDUCE` instructions import
//! and call any Python function, so `torch.load(weights_only=False)` of an untrusted file runs its
//! author's code. This reader interprets the pickle with its own, data-only virtual machine: it
//! never imports, calls or executes anything. `GLOBAL`/`STACK_GLOBAL` are accepted only for a short
//! allow-list (the tensor and parameter rebuild functions, `collections.OrderedDict`, the storage
//! types and dtypes, `_codecs.encode` for bytes), each of which this module implements itself as a
//! pure data constructor; any other global is refused, with an error that names it, as soon as it
//! is read. So are the opcodes `torch.save` never writes (INST, OBJ, EXT*, protocol 0's text forms,
//! out-of-band buffers); BUILD is accepted only on a dict, and its state (a state dict's `_metadata`)
//! is ignored. Every size, offset and stride read from the file is checked, with overflow-checked
//! arithmetic, against the bytes actually there, and the machine's stack, memo, object count and
//! nesting are bounded, so a hostile or truncated file yields an error, never a panic, an
//! out-of-bounds read or an allocation out of proportion to the file. (One exception by design: a
//! tensor with stride-0 dims, as `expand` makes, is larger than its storage when gathered; see
//! [`PtArchive::data`].)
//!
//! # Layout
//!
//! This file is the archive API ([`PtArchive`], [`PtTensor`], [`PtDtype`]) and the torch layout
//! on top of the zip (the folder, `byteorder`, the storages' records, the tensors' extents). Below
//! it, each depending only on the ones further down: `zip.rs` (the central directory and the
//! stored records), `pickle.rs` (the data-only machine, with its allow-list in `globals.rs` and
//! its opcode table in `opcodes.rs`), `dtype.rs`, and `problem.rs` (how errors are worded).

mod dtype;
mod globals;
mod opcodes;
mod pickle;
mod problem;
mod zip;

pub use dtype::PtDtype;

use crate::error::Result;
use pickle::Flat;
use problem::{Cx, CORRUPT, RESAVE};
use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use zip::{read_zip, record_bytes, Record, EOCD_LEN};

/// One tensor of a `.pt` archive: where its elements are, not the elements themselves.
#[derive(Clone, Debug)]
pub struct PtTensor {
    /// The dotted key: nested dicts and lists are flattened with `.` (`{"model": {"a.b": t}}` gives
    /// `model.a.b`, `{"layers": [t]}` gives `layers.0`); a file holding a bare tensor gives `""`.
    pub name: String,
    pub dtype: PtDtype,
    pub shape: Vec<usize>,
    /// The zip record holding the storage.
    record: String,
    /// In elements, from the start of the storage.
    offset: usize,
    /// In elements.
    strides: Vec<usize>,
}

impl PtTensor {
    /// Number of elements (1 for a 0-d tensor).
    pub fn numel(&self) -> usize {
        // Checked at open to fit, together with the element size.
        self.shape.iter().product()
    }

    /// Size of [`PtArchive::data`]'s result in bytes.
    pub fn nbytes(&self) -> usize {
        self.numel() * self.dtype.size()
    }

    /// Whether [`PtArchive::data`] can borrow the bytes instead of gathering them.
    pub fn is_contiguous(&self) -> bool {
        self.numel() == 0 || contiguous_tail(&self.shape, &self.strides) == 0
    }
}

/// A PyTorch `.pt` archive, memory-mapped; the pickle is parsed at open, tensor bytes are read lazily.
pub struct PtArchive {
    path: PathBuf,
    map: memmap2::Mmap,
    records: HashMap<String, Record>,
    tensors: Vec<PtTensor>,
    /// Name to position in `tensors`.
    by_name: HashMap<String, usize>,
    other: Vec<(String, String)>,
}

impl std::fmt::Debug for PtArchive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PtArchive").field("path", &self.path).field("tensors", &self.tensors.len()).finish()
    }
}

impl PtArchive {
    /// Map the file, read its zip directory, and interpret its pickle (see the module docs for
    /// what is accepted). Fails on anything that is not a readable, little-endian, data-only
    /// checkpoint whose tensors all lie inside their storages.
    pub fn open(path: &Path) -> Result<PtArchive> {
        let cx = Cx { path };
        let file = std::fs::File::open(path)
            .map_err(|e| cx.err(format!("cannot be opened ({e})"), "check the path and its permissions"))?;
        let len = file.metadata().map_err(|e| cx.err(format!("cannot be read ({e})"), "check the file"))?.len();
        if len < EOCD_LEN as u64 {
            return Err(cx.err(format!("is only {len} bytes, too short for a zip archive"), CORRUPT));
        }
        // SAFETY: the mapping is read-only; a checkpoint modified while in use is the user's error
        // and at worst yields wrong values, as with any reader of a changing file.
        let map = unsafe { memmap2::Mmap::map(&file) }
            .map_err(|e| cx.err(format!("cannot be memory-mapped ({e})"), "check the file"))?;
        let records = read_zip(&cx, &map)?;
        let folder = find_folder(&cx, &records)?;

        let byteorder = format!("{folder}/byteorder");
        if records.contains_key(&byteorder) {
            let order = record_bytes(&map, &records, &byteorder).map_err(|p| p.at(&cx))?;
            match std::str::from_utf8(order).map(str::trim) {
                Ok("little") => {}
                Ok("big") => {
                    return Err(cx.err(
                        "was saved on a big-endian machine (`byteorder` is `big`), which this reader does not support",
                        "load and re-save it with PyTorch on a little-endian machine, or convert it to safetensors",
                    ))
                }
                _ => return Err(cx.err("has an unreadable `byteorder` record", CORRUPT)),
            }
        }

        let pickle_name = format!("{folder}/data.pkl");
        let pickle = record_bytes(&map, &records, &pickle_name).map_err(|p| p.at(&cx))?;
        let Flat { tensors, other, .. } = pickle::load(&cx, pickle)?;
        let by_name: HashMap<String, usize> = tensors.iter().enumerate().map(|(i, t)| (t.0.clone(), i)).collect();
        let mut seen = HashSet::new();
        for name in tensors.iter().map(|t| &t.0).chain(other.iter().map(|o| &o.0)) {
            if !seen.insert(name.as_str()) {
                return Err(cx.err(format!("has two entries that both flatten to the name `{name}`"), RESAVE));
            }
        }

        let mut out = Vec::with_capacity(tensors.len());
        for (name, spec) in tensors {
            let record = format!("{folder}/data/{}", spec.key);
            let bytes = record_bytes(&map, &records, &record)
                .map_err(|p| cx.err(format!("tensor `{name}`: {}", p.what), p.todo))?;
            let t = PtTensor {
                name,
                dtype: spec.dtype,
                shape: spec.shape,
                record,
                offset: spec.offset,
                strides: spec.strides,
            };
            check_extent(&cx, &t, bytes.len())?;
            out.push(t);
        }
        Ok(PtArchive { path: path.to_path_buf(), map, records, tensors: out, by_name, other })
    }

    /// The file this archive was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every tensor, in pickle (insertion) order.
    pub fn tensors(&self) -> &[PtTensor] {
        &self.tensors
    }

    /// The tensor with this dotted name.
    pub fn get(&self, name: &str) -> Option<&PtTensor> {
        self.by_name.get(name).map(|&i| &self.tensors[i])
    }

    /// Non-tensor plain values found in the dict (name, short description), e.g. `("epoch", "int 3")`,
    /// `("lr", "float 0.5")`, `("opt", "empty dict")`; reported, never executed.
    pub fn other_entries(&self) -> &[(String, String)] {
        &self.other
    }

    /// The tensor's elements in row-major (C-contiguous) order, little-endian: borrowed from the mapping
    /// when the stored tensor is contiguous, gathered through its strides otherwise. A stride-0 (expanded)
    /// tensor gathers to more bytes than the file holds: check [`PtTensor::nbytes`] first if that matters.
    pub fn data(&self, t: &PtTensor) -> Result<Cow<'_, [u8]>> {
        let cx = Cx { path: &self.path };
        // `t` may come from another archive; everything is checked again rather than trusted.
        if !self.records.contains_key(&t.record) {
            return Err(cx.err(
                format!("tensor `{}` is not from this archive (there is no record `{}`)", t.name, t.record),
                "pass a tensor from this archive's `tensors()`",
            ));
        }
        let bytes = record_bytes(&self.map, &self.records, &t.record)
            .map_err(|p| cx.err(format!("tensor `{}`: {}", t.name, p.what), p.todo))?;
        let extent = check_extent(&cx, t, bytes.len())?;
        let elem = t.dtype.size();
        let Some(numel) = extent else { return Ok(Cow::Borrowed(&[])) };
        let k = contiguous_tail(&t.shape, &t.strides);
        if k == 0 {
            return Ok(Cow::Borrowed(&bytes[t.offset * elem..(t.offset + numel) * elem]));
        }
        // Dims k.. are laid out row-major among themselves: copy them as one block per index of
        // the outer dims, walked like an odometer.
        let block = t.shape[k..].iter().product::<usize>() * elem;
        let mut out = Vec::new();
        out.try_reserve_exact(numel * elem).map_err(|_| {
            cx.err(
                format!("tensor `{}` needs {} bytes, which cannot be allocated", t.name, numel * elem),
                "free memory",
            )
        })?;
        let mut idx = vec![0usize; k];
        let mut pos = t.offset * elem;
        loop {
            out.extend_from_slice(&bytes[pos..pos + block]);
            let mut d = k;
            loop {
                if d == 0 {
                    return Ok(Cow::Owned(out));
                }
                d -= 1;
                idx[d] += 1;
                pos += t.strides[d] * elem;
                if idx[d] < t.shape[d] {
                    break;
                }
                pos -= t.strides[d] * elem * t.shape[d];
                idx[d] = 0;
            }
        }
    }
}

/// The number of leading dims that are not laid out row-major: 0 means contiguous. Dims of size
/// 1 never move the index, so their stride is irrelevant (as in `torch.Tensor.is_contiguous`).
fn contiguous_tail(shape: &[usize], strides: &[usize]) -> usize {
    let mut expected = 1usize;
    let mut k = shape.len();
    while k > 0 && (shape[k - 1] == 1 || strides[k - 1] == expected) {
        // No overflow: the extent check bounds the product by the storage size.
        expected = expected.saturating_mul(shape[k - 1]);
        k -= 1;
    }
    k
}

/// Checks that the tensor lies inside its storage of `len` bytes; the element count, or None when
/// it has no elements.
fn check_extent(cx: &Cx, t: &PtTensor, len: usize) -> Result<Option<usize>> {
    let bad = |what: String| cx.err(format!("tensor `{}` {what}", t.name), CORRUPT);
    if t.shape.len() != t.strides.len() {
        return Err(bad(format!("has {} sizes but {} strides", t.shape.len(), t.strides.len())));
    }
    let elem = t.dtype.size();
    let numel = t.shape.iter().try_fold(1usize, |n, &s| n.checked_mul(s));
    let nbytes = numel.and_then(|n| n.checked_mul(elem));
    let Some(numel) = numel.filter(|_| nbytes.is_some()) else {
        return Err(bad(format!("has shape {:?}, whose byte size overflows", t.shape)));
    };
    if numel == 0 {
        return Ok(None);
    }
    let last =
        t.shape.iter().zip(&t.strides).try_fold(t.offset, |acc, (&s, &st)| acc.checked_add((s - 1).checked_mul(st)?));
    let end = last.and_then(|l| l.checked_add(1)).and_then(|e| e.checked_mul(elem));
    match end {
        Some(end) if end <= len => Ok(Some(numel)),
        _ => Err(bad(format!(
            "(shape {:?}, strides {:?}, offset {}) reaches past the end of its {}-byte storage",
            t.shape, t.strides, t.offset, len
        ))),
    }
}

/// The one top-level folder holding `data.pkl`.
fn find_folder(cx: &Cx, records: &HashMap<String, Record>) -> Result<String> {
    let mut folders: Vec<&str> = records
        .keys()
        .filter_map(|n| n.strip_suffix("/data.pkl"))
        .filter(|f| !f.is_empty() && !f.contains('/'))
        .collect();
    folders.sort_unstable();
    match folders.as_slice() {
        [one] => Ok(one.to_string()),
        [] if records.keys().any(|n| n.ends_with("constants.pkl") || n.contains("/code/")) => Err(cx.err(
            "is a TorchScript archive (`torch.jit.save`), not a `torch.save` checkpoint",
            "save the model's `state_dict()` with `torch.save` instead",
        )),
        [] => {
            Err(cx
                .err("is a zip archive without a `<folder>/data.pkl` record, so not a `torch.save` checkpoint", RESAVE))
        }
        many => Err(cx.err(format!("has several `data.pkl` records (in {})", many.join(", ")), RESAVE)),
    }
}
