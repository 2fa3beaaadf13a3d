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

use crate::error::{LoadError, Result};
use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::fmt::Display;
use std::path::{Path, PathBuf};

/// A tensor element type that `.pt` files can hold and this reader supports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PtDtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl PtDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            PtDtype::F64 | PtDtype::I64 => 8,
            PtDtype::F32 | PtDtype::I32 => 4,
            PtDtype::F16 | PtDtype::BF16 | PtDtype::I16 => 2,
            PtDtype::I8 | PtDtype::U8 | PtDtype::Bool => 1,
        }
    }

    /// PyTorch's name for it (`torch.<name>`).
    pub fn name(self) -> &'static str {
        match self {
            PtDtype::F64 => "float64",
            PtDtype::F32 => "float32",
            PtDtype::F16 => "float16",
            PtDtype::BF16 => "bfloat16",
            PtDtype::I64 => "int64",
            PtDtype::I32 => "int32",
            PtDtype::I16 => "int16",
            PtDtype::I8 => "int8",
            PtDtype::U8 => "uint8",
            PtDtype::Bool => "bool",
        }
    }

    const ALL: [PtDtype; 10] = [
        PtDtype::F64,
        PtDtype::F32,
        PtDtype::F16,
        PtDtype::BF16,
        PtDtype::I64,
        PtDtype::I32,
        PtDtype::I16,
        PtDtype::I8,
        PtDtype::U8,
        PtDtype::Bool,
    ];

    /// The legacy typed-storage class that persistent ids name, e.g. `FloatStorage`.
    fn storage_name(self) -> &'static str {
        match self {
            PtDtype::F64 => "DoubleStorage",
            PtDtype::F32 => "FloatStorage",
            PtDtype::F16 => "HalfStorage",
            PtDtype::BF16 => "BFloat16Storage",
            PtDtype::I64 => "LongStorage",
            PtDtype::I32 => "IntStorage",
            PtDtype::I16 => "ShortStorage",
            PtDtype::I8 => "CharStorage",
            PtDtype::U8 => "ByteStorage",
            PtDtype::Bool => "BoolStorage",
        }
    }
}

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
        if pickle.len() > MAX_PICKLE_BYTES {
            return Err(cx.err(
                format!(
                    "has a {} MiB pickle, more than the {} MiB this reader accepts",
                    pickle.len() >> 20,
                    MAX_PICKLE_BYTES >> 20
                ),
                "convert it to safetensors",
            ));
        }
        let vm = Vm::run(&cx, pickle)?;

        let mut flat = Flat { tensors: Vec::new(), other: Vec::new(), budget: VISIT_BUDGET };
        vm.flatten(vm.root, String::new(), 0, &mut flat)?;
        let Flat { tensors, other, .. } = flat;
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

// ---------------------------------------------------------------------------------------------
// Errors

const CORRUPT: &str = "the file is truncated or corrupt; copy or download it again";
const RESAVE: &str = "re-save it with `torch.save(model.state_dict(), path)`, or convert it to safetensors";

struct Cx<'p> {
    path: &'p Path,
}

impl Cx<'_> {
    fn err(&self, what: impl Display, todo: &str) -> LoadError {
        LoadError::Checkpoint(format!("{}: {what}; {todo}", self.path.display()))
    }
}

/// What is wrong and what to do, before the caller adds the file (and maybe the tensor).
struct Problem {
    what: String,
    todo: &'static str,
}

impl Problem {
    fn at(self, cx: &Cx) -> LoadError {
        cx.err(self.what, self.todo)
    }
}

// ---------------------------------------------------------------------------------------------
// Zip

const EOCD_LEN: usize = 22;
/// A checkpoint has one record per storage; the largest models have ~1e5.
const MAX_RECORDS: u64 = 1 << 22;
const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOCATOR_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;

/// A zip entry: where its bytes are in the file.
#[derive(Clone, Copy, Debug)]
struct Record {
    start: usize,
    len: usize,
    method: u16,
    flags: u16,
}

/// Little-endian field reads that fail instead of panicking at the end of the input.
#[derive(Clone, Copy)]
struct Le<'a>(&'a [u8]);

impl<'a> Le<'a> {
    fn bytes(self, at: usize, n: usize) -> Option<&'a [u8]> {
        self.0.get(at..at.checked_add(n)?)
    }
    fn u16(self, at: usize) -> Option<u16> {
        Some(u16::from_le_bytes(self.bytes(at, 2)?.try_into().ok()?))
    }
    fn u32(self, at: usize) -> Option<u32> {
        Some(u32::from_le_bytes(self.bytes(at, 4)?.try_into().ok()?))
    }
    fn u64(self, at: usize) -> Option<u64> {
        Some(u64::from_le_bytes(self.bytes(at, 8)?.try_into().ok()?))
    }
}

fn read_zip(cx: &Cx, map: &[u8]) -> Result<HashMap<String, Record>> {
    let z = Le(map);
    let corrupt = |what: &str| cx.err(format!("is not a readable zip archive ({what})"), CORRUPT);
    let eocd = find_eocd(map).ok_or_else(|| {
        if map.first() == Some(&0x80) {
            cx.err(
                "is a bare pickle, not a zip archive: the legacy format of `torch.save` before PyTorch 1.6 \
                 (or `_use_new_zipfile_serialization=False`), which this reader does not support",
                "re-save it with `torch.save` from PyTorch 1.6 or newer",
            )
        } else {
            cx.err(
                "has no zip end-of-central-directory record, so it is truncated or not a zip archive",
                "check that it is a complete `torch.save` checkpoint (copy or download it again)",
            )
        }
    })?;
    let e = |off| z.u16(eocd + off).unwrap_or(0);
    let (disk, cd_disk) = (e(4), e(6));
    let mut entries = u64::from(e(10));
    let mut cd_size = u64::from(z.u32(eocd + 12).unwrap_or(0));
    let mut cd_offset = u64::from(z.u32(eocd + 16).unwrap_or(0));
    let needs64 = entries == 0xFFFF || cd_size == 0xFFFF_FFFF || cd_offset == 0xFFFF_FFFF;
    let has_locator = eocd >= 20 && z.u32(eocd - 20) == Some(EOCD64_LOCATOR_SIG);
    if has_locator {
        let loc = eocd - 20;
        let at = z.u64(loc + 8).and_then(|a| usize::try_from(a).ok()).ok_or_else(|| corrupt("bad ZIP64 locator"))?;
        if z.u32(at) != Some(EOCD64_SIG) || at > loc {
            return Err(corrupt("the ZIP64 end-of-central-directory record is missing"));
        }
        let r = |off| z.u64(at + off).ok_or_else(|| corrupt("the ZIP64 end-of-central-directory record is cut short"));
        if z.u32(at + 16) != Some(0) || z.u32(at + 20) != Some(0) || z.u32(loc + 4) != Some(0) {
            return Err(cx.err("is a multi-disk (split) zip archive", "join the parts into one file"));
        }
        entries = r(32)?;
        cd_size = r(40)?;
        cd_offset = r(48)?;
    } else if needs64 {
        return Err(corrupt("ZIP64 sizes without a ZIP64 end-of-central-directory locator"));
    } else if disk != 0 || cd_disk != 0 {
        return Err(cx.err("is a multi-disk (split) zip archive", "join the parts into one file"));
    }

    let cd_start = usize::try_from(cd_offset).map_err(|_| corrupt("central directory offset out of range"))?;
    let cd_len = usize::try_from(cd_size).map_err(|_| corrupt("central directory size out of range"))?;
    let cd_end = cd_start
        .checked_add(cd_len)
        .filter(|&end| end <= eocd)
        .ok_or_else(|| corrupt("central directory out of range"))?;
    // Each entry takes at least 46 bytes, which bounds the allocation by the file size.
    if entries > (cd_len / 46) as u64 {
        return Err(corrupt("more central-directory entries than fit in it"));
    }
    if entries > MAX_RECORDS {
        return Err(
            cx.err(format!("has {entries} zip entries, more than the {MAX_RECORDS} this reader accepts"), RESAVE)
        );
    }
    let mut records = HashMap::new();
    let mut at = cd_start;
    for _ in 0..entries {
        let cut = || corrupt("a central-directory entry is cut short");
        if at.checked_add(46).is_none_or(|end| end > cd_end) || z.u32(at) != Some(CENTRAL_SIG) {
            return Err(corrupt("a central-directory entry is damaged"));
        }
        let flags = z.u16(at + 8).ok_or_else(cut)?;
        let method = z.u16(at + 10).ok_or_else(cut)?;
        let mut csize = u64::from(z.u32(at + 20).ok_or_else(cut)?);
        let mut usize_ = u64::from(z.u32(at + 24).ok_or_else(cut)?);
        let name_len = usize::from(z.u16(at + 28).ok_or_else(cut)?);
        let extra_len = usize::from(z.u16(at + 30).ok_or_else(cut)?);
        let comment_len = usize::from(z.u16(at + 32).ok_or_else(cut)?);
        let mut disk_start = u32::from(z.u16(at + 34).ok_or_else(cut)?);
        let mut local = u64::from(z.u32(at + 42).ok_or_else(cut)?);
        let name_bytes = z.bytes(at + 46, name_len).ok_or_else(cut)?;
        let extra = z.bytes(at + 46 + name_len, extra_len).ok_or_else(cut)?;
        let next = at + 46 + name_len + extra_len + comment_len;
        if next > cd_end {
            return Err(cut());
        }
        let name = String::from_utf8_lossy(name_bytes).into_owned();

        // ZIP64 extra field: holds, in this order, only those values whose 32-bit field is saturated.
        let mut x = 0;
        while x + 4 <= extra.len() {
            let (id, size) = (Le(extra).u16(x).unwrap_or(0), usize::from(Le(extra).u16(x + 2).unwrap_or(0)));
            let data = Le(extra).bytes(x + 4, size).ok_or_else(|| corrupt("a zip extra field is cut short"))?;
            if id == 0x0001 {
                let mut f = 0;
                let mut next64 = |what| {
                    let v = Le(data).u64(f).ok_or_else(|| corrupt(what));
                    f += 8;
                    v
                };
                if usize_ == 0xFFFF_FFFF {
                    usize_ = next64("the ZIP64 extra field lacks the size")?;
                }
                if csize == 0xFFFF_FFFF {
                    csize = next64("the ZIP64 extra field lacks the compressed size")?;
                }
                if local == 0xFFFF_FFFF {
                    local = next64("the ZIP64 extra field lacks the offset")?;
                }
                if disk_start == 0xFFFF {
                    disk_start = Le(data).u32(f).ok_or_else(|| corrupt("the ZIP64 extra field lacks the disk"))?;
                }
            }
            x += 4 + size;
        }
        if disk_start != 0 {
            return Err(cx.err("is a multi-disk (split) zip archive", "join the parts into one file"));
        }

        let local = usize::try_from(local).map_err(|_| corrupt("entry offset out of range"))?;
        let len = usize::try_from(csize).map_err(|_| corrupt("entry size out of range"))?;
        if method == 0 && csize != usize_ {
            return Err(corrupt(&format!("stored entry `{name}` has different packed and unpacked sizes")));
        }
        // The local header repeats the name but has its own extra field (torch pads it to align
        // the data to 64 bytes), so the data starts after *its* lengths.
        let lh = Le(map);
        if lh.u32(local) != Some(LOCAL_SIG) {
            return Err(corrupt(&format!("the local header of `{name}` is missing")));
        }
        let local_name_len = usize::from(lh.u16(local + 26).ok_or_else(cut)?);
        let local_extra_len = usize::from(lh.u16(local + 28).ok_or_else(cut)?);
        if lh.bytes(local + 30, local_name_len) != Some(name_bytes) {
            return Err(corrupt(&format!("the local header of `{name}` disagrees with the central directory")));
        }
        let start = local + 30 + local_name_len + local_extra_len;
        if start.checked_add(len).is_none_or(|end| end > map.len()) {
            return Err(corrupt(&format!("entry `{name}` reaches past the end of the file")));
        }
        // Two entries of one name would let two readers see different files.
        if records.insert(name.clone(), Record { start, len, method, flags }).is_some() {
            return Err(corrupt(&format!("the entry `{name}` appears twice")));
        }
        at = next;
    }
    Ok(records)
}

/// The offset of the end-of-central-directory record: the last signature in the final 64 KiB + 22
/// bytes (the comment is at most 64 KiB) whose comment length fits the file.
fn find_eocd(map: &[u8]) -> Option<usize> {
    let z = Le(map);
    let last = map.len().checked_sub(EOCD_LEN)?;
    let first = last.saturating_sub(0xFFFF);
    (first..=last).rev().find(|&p| {
        z.u32(p) == Some(EOCD_SIG) && z.u16(p + 20).is_some_and(|c| p + EOCD_LEN + usize::from(c) <= map.len())
    })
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

fn record_bytes<'m>(
    map: &'m [u8],
    records: &HashMap<String, Record>,
    name: &str,
) -> std::result::Result<&'m [u8], Problem> {
    let Some(r) = records.get(name) else {
        return Err(Problem { what: format!("has no record `{name}`"), todo: CORRUPT });
    };
    if r.flags & 1 != 0 {
        return Err(Problem {
            what: format!("record `{name}` is encrypted"),
            todo: "save it again without encryption",
        });
    }
    if r.method != 0 {
        let kind = match r.method {
            8 => " (deflate)",
            9 => " (deflate64)",
            12 => " (bzip2)",
            14 => " (lzma)",
            93 => " (zstd)",
            _ => "",
        };
        return Err(Problem {
            what: format!(
                "record `{name}` is compressed with zip method {}{kind}; `torch.save` stores records uncompressed",
                r.method
            ),
            todo: "re-save it with `torch.save`, or re-zip it without compression (`zip -0`)",
        });
    }
    // In range: checked when the directory was read.
    map.get(r.start..r.start + r.len).ok_or(Problem { what: format!("record `{name}` is out of range"), todo: CORRUPT })
}

// ---------------------------------------------------------------------------------------------
// Pickle

/// Real state-dict pickles take ~100 bytes a tensor; this is far above any model's.
const MAX_PICKLE_BYTES: usize = 256 << 20;
const MAX_OBJECTS: usize = 16 << 20;
const MAX_STACK: usize = 1 << 20;
const MAX_MEMO: usize = 16 << 20;
/// Containers inside containers (marks open at once, and dict levels when flattening).
const MAX_NESTING: usize = 256;
const MAX_RANK: usize = 64;
/// Objects visited when flattening: bounds a small pickle that shares one list many times over
/// (each visit of a tensor costs a copy of its description; real checkpoints have at most ~1e5).
const VISIT_BUDGET: usize = 1 << 20;

/// An index into the VM's object arena. Python objects are shared by reference (the memo hands
/// out the same list twice, and APPENDS mutates it afterwards), so values live in one arena and
/// containers hold indices; cyclic references are harmless there.
type Id = usize;

#[derive(Debug)]
enum Obj {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond i64, of this many bytes.
    BigInt(usize),
    Float(f64),
    Str(String),
    /// Only the length matters to a reader that never uses the contents.
    Bytes(usize),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Global(Global),
    Storage(Box<Storage>),
    Tensor(Box<TensorSpec>),
}

/// The allowed globals, each implemented here as a data constructor.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Global {
    RebuildTensorV2,
    RebuildTensor,
    RebuildParameter,
    RebuildParameterWithState,
    OrderedDict,
    StorageType(PtDtype),
    Dtype(PtDtype),
    /// `_codecs.encode(str, 'latin1')`: how protocol 2 spells a `bytes` object.
    CodecsEncode,
}

impl Global {
    fn resolve(cx: &Cx, module: &str, name: &str) -> Result<Global> {
        let g = match (module, name) {
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("_codecs", "encode") => Global::CodecsEncode,
            // Torch uses it only for the dtypes without a legacy storage type (float8, uint16, ...).
            ("torch._utils", "_rebuild_tensor_v3") => {
                return Err(cx.err(
                    format!(
                        "holds tensors of a dtype new in PyTorch 2 (float8, uint16, ...: saved by \
                         `torch._utils._rebuild_tensor_v3`), which this reader does not support (it reads {})",
                        supported_list()
                    ),
                    "convert those tensors to a supported dtype before saving, or convert the file to safetensors",
                ))
            }
            ("torch", n) => {
                if let Some(d) = PtDtype::ALL.iter().find(|d| d.storage_name() == n) {
                    Global::StorageType(*d)
                } else if let Some(d) = PtDtype::ALL.iter().find(|d| d.name() == n) {
                    Global::Dtype(*d)
                } else if n.ends_with("Storage") || UNSUPPORTED_DTYPES.contains(&n) {
                    return Err(cx.err(
                        format!(
                            "holds tensors of type `torch.{n}`, which this reader does not support (it reads {})",
                            supported_list()
                        ),
                        "convert those tensors to a supported dtype before saving, or convert the file to safetensors",
                    ));
                } else {
                    return Err(refusal(cx, module, name));
                }
            }
            _ => return Err(refusal(cx, module, name)),
        };
        Ok(g)
    }

    fn describe(self) -> String {
        match self {
            Global::RebuildTensorV2 => "function torch._utils._rebuild_tensor_v2".into(),
            Global::RebuildTensor => "function torch._utils._rebuild_tensor".into(),
            Global::RebuildParameter => "function torch._utils._rebuild_parameter".into(),
            Global::RebuildParameterWithState => "function torch._utils._rebuild_parameter_with_state".into(),
            Global::OrderedDict => "type collections.OrderedDict".into(),
            Global::StorageType(d) => format!("type torch.{}", d.storage_name()),
            Global::Dtype(d) => format!("dtype torch.{}", d.name()),
            Global::CodecsEncode => "function _codecs.encode".into(),
        }
    }
}

/// Torch dtypes that are data, not code, but that this reader cannot return.
const UNSUPPORTED_DTYPES: &[&str] = &[
    "complex32",
    "complex64",
    "complex128",
    "float8_e4m3fn",
    "float8_e5m2",
    "float8_e4m3fnuz",
    "float8_e5m2fnuz",
    "uint16",
    "uint32",
    "uint64",
    "qint8",
    "quint8",
    "qint32",
    "quint4x2",
    "quint2x4",
];

fn supported_list() -> String {
    PtDtype::ALL.iter().map(|d| d.name()).collect::<Vec<_>>().join(", ")
}

fn refusal(cx: &Cx, module: &str, name: &str) -> LoadError {
    cx.err(
        format!(
            "refusing to load it: its pickle asks to call `{module}.{name}`, which could run code; only tensors, \
             dicts, lists and plain values are allowed"
        ),
        "convert it with a trusted Python (`torch.load(path, weights_only=True)`, then safetensors' `save_file`) \
         if you trust its origin",
    )
}

#[derive(Debug)]
struct Storage {
    key: String,
    dtype: PtDtype,
}

#[derive(Debug, Clone)]
struct TensorSpec {
    key: String,
    dtype: PtDtype,
    offset: usize,
    shape: Vec<usize>,
    strides: Vec<usize>,
}

/// What flattening found: tensors and plain values by dotted name, in order.
struct Flat {
    tensors: Vec<(String, TensorSpec)>,
    other: Vec<(String, String)>,
    /// Objects still to visit.
    budget: usize,
}

struct Vm<'c, 'p> {
    cx: &'c Cx<'p>,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    /// Stack lengths at each open MARK.
    marks: Vec<usize>,
    memo: HashMap<u32, Id>,
    root: Id,
}

/// The pickle opcodes with CPython's `pickletools` names, including those refused (for messages).
macro_rules! opcodes {
    ($($name:ident = $code:expr,)*) => {
        mod op {
            $(pub const $name: u8 = $code;)*
        }

        fn opcode_name(code: u8) -> &'static str {
            match code {
                $(op::$name => stringify!($name),)*
                _ => "unknown",
            }
        }
    };
}

opcodes! {
    MARK = b'(',
    STOP = b'.',
    POP = b'0',
    POP_MARK = b'1',
    DUP = b'2',
    FLOAT = b'F',
    INT = b'I',
    BININT = b'J',
    BININT1 = b'K',
    LONG = b'L',
    BININT2 = b'M',
    NONE = b'N',
    PERSID = b'P',
    BINPERSID = b'Q',
    REDUCE = b'R',
    STRING = b'S',
    BINSTRING = b'T',
    SHORT_BINSTRING = b'U',
    UNICODE = b'V',
    BINUNICODE = b'X',
    APPEND = b'a',
    BUILD = b'b',
    GLOBAL = b'c',
    DICT = b'd',
    EMPTY_DICT = b'}',
    APPENDS = b'e',
    GET = b'g',
    BINGET = b'h',
    INST = b'i',
    LONG_BINGET = b'j',
    LIST = b'l',
    EMPTY_LIST = b']',
    OBJ = b'o',
    PUT = b'p',
    BINPUT = b'q',
    LONG_BINPUT = b'r',
    SETITEM = b's',
    TUPLE = b't',
    EMPTY_TUPLE = b')',
    SETITEMS = b'u',
    BINFLOAT = b'G',
    PROTO = 0x80,
    NEWOBJ = 0x81,
    EXT1 = 0x82,
    EXT2 = 0x83,
    EXT4 = 0x84,
    TUPLE1 = 0x85,
    TUPLE2 = 0x86,
    TUPLE3 = 0x87,
    NEWTRUE = 0x88,
    NEWFALSE = 0x89,
    LONG1 = 0x8a,
    LONG4 = 0x8b,
    BINBYTES = b'B',
    SHORT_BINBYTES = b'C',
    SHORT_BINUNICODE = 0x8c,
    BINUNICODE8 = 0x8d,
    BINBYTES8 = 0x8e,
    EMPTY_SET = 0x8f,
    ADDITEMS = 0x90,
    FROZENSET = 0x91,
    NEWOBJ_EX = 0x92,
    STACK_GLOBAL = 0x93,
    MEMOIZE = 0x94,
    FRAME = 0x95,
    BYTEARRAY8 = 0x96,
    NEXT_BUFFER = 0x97,
    READONLY_BUFFER = 0x98,
}

impl<'c, 'p> Vm<'c, 'p> {
    /// Interprets the pickle up to STOP.
    fn run(cx: &'c Cx<'p>, data: &[u8]) -> Result<Vm<'c, 'p>> {
        let mut vm = Vm { cx, objs: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: HashMap::new(), root: 0 };
        let mut inp = Input { data, pos: 0 };
        loop {
            let at = inp.pos;
            let Some(&code) = data.get(at) else {
                return Err(vm.bad(at, "ends before its STOP opcode"));
            };
            inp.pos += 1;
            vm.step(&mut inp, code).map_err(|e| match e {
                Step::Err(e) => e,
                Step::Msg(m) => vm.bad(at, &format!("{} ({}): {m}", opcode_name(code), op_hex(code))),
            })?;
            if code == op::STOP {
                return Ok(vm);
            }
        }
    }

    fn bad(&self, at: usize, what: &str) -> LoadError {
        self.cx.err(format!("its pickle (`data.pkl`) is malformed at byte {at}: {what}"), CORRUPT)
    }

    fn step(&mut self, inp: &mut Input, code: u8) -> Result<(), Step> {
        match code {
            op::PROTO => {
                let v = inp.u8()?;
                if v > 5 {
                    return Err(msg(format!("pickle protocol {v} is newer than the 5 this reader knows")));
                }
            }
            op::FRAME => {
                // Frames only group opcodes for buffered reading; the opcodes inside are read as usual.
                inp.u64()?;
            }
            op::STOP => {
                self.root = self.pop()?;
            }
            op::MARK => {
                if self.marks.len() >= MAX_NESTING {
                    return Err(msg(format!("more than {MAX_NESTING} nested containers")));
                }
                self.marks.push(self.stack.len());
            }
            op::POP => {
                // As CPython: a MARK on top is popped like a value.
                if self.marks.last() == Some(&self.stack.len()) {
                    self.marks.pop();
                } else {
                    self.pop()?;
                }
            }
            op::POP_MARK => {
                self.pop_mark()?;
            }
            op::DUP => {
                let top = self.top()?;
                self.push_id(top)?;
            }
            op::EMPTY_DICT => self.push(Obj::Dict(Vec::new()))?,
            op::EMPTY_LIST => self.push(Obj::List(Vec::new()))?,
            op::EMPTY_TUPLE => self.push(Obj::Tuple(Vec::new()))?,
            op::TUPLE => {
                let items = self.pop_mark()?;
                self.push(Obj::Tuple(items))?;
            }
            op::TUPLE1..=op::TUPLE3 => {
                let n = usize::from(code - op::TUPLE1 + 1);
                let items = self.pop_n(n)?;
                self.push(Obj::Tuple(items))?;
            }
            op::LIST => {
                let items = self.pop_mark()?;
                self.push(Obj::List(items))?;
            }
            op::DICT => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                self.push(Obj::Dict(pairs))?;
            }
            op::APPEND => {
                let v = self.pop()?;
                let list = self.top()?;
                self.list_mut(list)?.push(v);
            }
            op::APPENDS => {
                let items = self.pop_mark()?;
                let list = self.top()?;
                self.list_mut(list)?.extend(items);
            }
            op::SETITEM => {
                let v = self.pop()?;
                let k = self.pop()?;
                let dict = self.top()?;
                self.dict_mut(dict)?.push((k, v));
            }
            op::SETITEMS => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                let dict = self.top()?;
                self.dict_mut(dict)?.extend(pairs);
            }
            op::BINPUT => {
                let i = inp.u8()?.into();
                self.put(i)?;
            }
            op::LONG_BINPUT => {
                let i = inp.u32()?;
                self.put(i)?;
            }
            op::MEMOIZE => {
                let i = u32::try_from(self.memo.len()).map_err(|_| msg("memo too large"))?;
                self.put(i)?;
            }
            op::BINGET => {
                let i = inp.u8()?.into();
                self.get(i)?;
            }
            op::LONG_BINGET => {
                let i = inp.u32()?;
                self.get(i)?;
            }
            op::BININT => {
                let v = inp.u32()? as i32;
                self.push(Obj::Int(v.into()))?;
            }
            op::BININT1 => {
                let v = inp.u8()?;
                self.push(Obj::Int(v.into()))?;
            }
            op::BININT2 => {
                let v = inp.u16()?;
                self.push(Obj::Int(v.into()))?;
            }
            op::LONG1 => {
                let n = usize::from(inp.u8()?);
                let b = inp.take(n)?;
                let obj = if n <= 8 {
                    // Two's complement, little-endian, sign-extended from its top byte.
                    let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) { 0xFF } else { 0 };
                    let mut buf = [fill; 8];
                    buf[..n].copy_from_slice(b);
                    Obj::Int(i64::from_le_bytes(buf))
                } else {
                    Obj::BigInt(n)
                };
                self.push(obj)?;
            }
            op::BINFLOAT => {
                let v = f64::from_bits(inp.u64()?.swap_bytes());
                self.push(Obj::Float(v))?;
            }
            op::NONE => self.push(Obj::None)?,
            op::NEWTRUE => self.push(Obj::Bool(true))?,
            op::NEWFALSE => self.push(Obj::Bool(false))?,
            op::BINUNICODE | op::SHORT_BINUNICODE | op::BINUNICODE8 => {
                let n = match code {
                    op::BINUNICODE => inp.u32()?.into(),
                    op::SHORT_BINUNICODE => inp.u8()?.into(),
                    _ => inp.u64()?,
                };
                // `take` checks the length against the bytes that are there before anything is allocated.
                let b = inp.take(usize::try_from(n).unwrap_or(usize::MAX))?;
                let s = std::str::from_utf8(b).map_err(|_| msg("a string that is not UTF-8"))?;
                self.push(Obj::Str(s.to_string()))?;
            }
            op::BINSTRING | op::SHORT_BINSTRING => {
                // Python 2 `str`: bytes, read as Latin-1 like `torch.load(encoding="latin1")`.
                let n = if code == op::BINSTRING {
                    let n = inp.u32()? as i32;
                    usize::try_from(n).map_err(|_| msg("a negative string length"))?
                } else {
                    usize::from(inp.u8()?)
                };
                let s = inp.take(n)?.iter().map(|&c| char::from(c)).collect();
                self.push(Obj::Str(s))?;
            }
            op::BINBYTES | op::SHORT_BINBYTES | op::BINBYTES8 => {
                let n = match code {
                    op::BINBYTES => inp.u32()?.into(),
                    op::SHORT_BINBYTES => inp.u8()?.into(),
                    _ => inp.u64()?,
                };
                let b = inp.take(usize::try_from(n).unwrap_or(usize::MAX))?;
                self.push(Obj::Bytes(b.len()))?;
            }
            op::GLOBAL => {
                let module = inp.line()?;
                let name = inp.line()?;
                let g = Global::resolve(self.cx, &module, &name).map_err(Step::Err)?;
                self.push(Obj::Global(g))?;
            }
            op::STACK_GLOBAL => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Obj::Str(module), Obj::Str(name)) = (&self.objs[module], &self.objs[name]) else {
                    return Err(msg("module and name are not strings"));
                };
                let g = Global::resolve(self.cx, module, name).map_err(Step::Err)?;
                self.push(Obj::Global(g))?;
            }
            op::REDUCE => {
                let args = self.pop()?;
                let f = self.pop()?;
                let out = self.reduce(f, args)?;
                self.push_id(out)?;
            }
            op::NEWOBJ | op::NEWOBJ_EX => {
                // `cls.__new__(cls, *args)`: only an empty OrderedDict can be made this way.
                if code == op::NEWOBJ_EX {
                    self.pop()?;
                }
                let _args = self.pop()?;
                let cls = self.pop()?;
                match self.objs[cls] {
                    Obj::Global(Global::OrderedDict) => self.push(Obj::Dict(Vec::new()))?,
                    _ => return Err(msg(format!("cannot create an instance of {}", self.what(cls)))),
                }
            }
            op::BUILD => {
                // An OrderedDict with attributes (a state dict's `_metadata`): the state is not needed.
                let _state = self.pop()?;
                let obj = self.top()?;
                if !matches!(self.objs[obj], Obj::Dict(_)) {
                    return Err(msg(format!("cannot set the state of {}", self.what(obj))));
                }
            }
            op::BINPERSID => {
                let pid = self.pop()?;
                let storage = self.persistent_load(pid)?;
                self.push(Obj::Storage(Box::new(storage)))?;
            }
            _ => {
                let what = format!(
                    "its pickle uses opcode {} ({}), which this reader does not support (it reads what \
                     `torch.save` writes with pickle protocols 2 to 5)",
                    opcode_name(code),
                    op_hex(code)
                );
                return Err(Step::Err(self.cx.err(what, RESAVE)));
            }
        }
        Ok(())
    }

    fn reduce(&mut self, f: Id, args: Id) -> Result<Id, Step> {
        let Obj::Global(g) = self.objs[f] else {
            return Err(msg(format!("cannot call {}", self.what(f))));
        };
        let Obj::Tuple(a) = &self.objs[args] else {
            return Err(msg("call arguments are not a tuple"));
        };
        let a = a.clone();
        let arity =
            |ok: bool| if ok { Ok(()) } else { Err(msg(format!("{} with {} arguments", g.describe(), a.len()))) };
        match g {
            Global::RebuildTensorV2 | Global::RebuildTensor => {
                // (storage, storage_offset, size, stride[, requires_grad, backward_hooks[, metadata]]); the
                // flags and hooks only matter to autograd.
                arity(if g == Global::RebuildTensor { a.len() == 4 } else { a.len() == 6 || a.len() == 7 })?;
                let Obj::Storage(s) = &self.objs[a[0]] else {
                    return Err(msg(format!("a tensor's storage is {}", self.what(a[0]))));
                };
                let (key, dtype) = (s.key.clone(), s.dtype);
                let offset = self.index(a[1])?;
                let shape = self.indices(a[2])?;
                let mut strides = self.indices(a[3])?;
                if shape.len() != strides.len() {
                    return Err(msg(format!("a tensor with {} sizes but {} strides", shape.len(), strides.len())));
                }
                // A size-1 dim never moves the index, so its stride (any value torch liked) is not
                // bounded by the extent check; zero keeps the gather's index arithmetic in range.
                for (st, _) in strides.iter_mut().zip(&shape).filter(|(_, &n)| n == 1) {
                    *st = 0;
                }
                self.push_obj(Obj::Tensor(Box::new(TensorSpec { key, dtype, offset, shape, strides })))
            }
            Global::RebuildParameter | Global::RebuildParameterWithState => {
                // (data, requires_grad, backward_hooks[, state]): a Parameter is its data for reading.
                arity(a.len() == if g == Global::RebuildParameter { 3 } else { 4 })?;
                if !matches!(self.objs[a[0]], Obj::Tensor(_)) {
                    return Err(msg(format!("a parameter wraps {}", self.what(a[0]))));
                }
                Ok(a[0])
            }
            Global::OrderedDict => {
                arity(a.is_empty())?;
                self.push_obj(Obj::Dict(Vec::new()))
            }
            Global::CodecsEncode => {
                arity(a.len() == 2)?;
                let (Obj::Str(s), Obj::Str(enc)) = (&self.objs[a[0]], &self.objs[a[1]]) else {
                    return Err(msg("_codecs.encode of non-strings"));
                };
                if enc != "latin1" && enc != "latin-1" {
                    return Err(msg(format!("_codecs.encode with encoding `{enc}`")));
                }
                if s.chars().any(|c| u32::from(c) > 0xFF) {
                    return Err(msg("_codecs.encode of a string outside Latin-1"));
                }
                let n = s.chars().count();
                self.push_obj(Obj::Bytes(n))
            }
            Global::StorageType(_) | Global::Dtype(_) => Err(msg(format!("cannot call {}", g.describe()))),
        }
    }

    /// BINPERSID's `('storage', storage_type, key, location, numel)`.
    fn persistent_load(&self, pid: Id) -> Result<Storage, Step> {
        let bad = || msg("a persistent id that is not ('storage', type, key, location, numel)");
        let Obj::Tuple(t) = &self.objs[pid] else { return Err(bad()) };
        let [tag, ty, key, _location, numel] = t.as_slice() else { return Err(bad()) };
        let (Obj::Str(tag), Obj::Global(ty), Obj::Str(key), Obj::Int(_)) =
            (&self.objs[*tag], &self.objs[*ty], &self.objs[*key], &self.objs[*numel])
        else {
            return Err(bad());
        };
        if tag != "storage" {
            return Err(bad());
        }
        let dtype = match ty {
            Global::StorageType(d) | Global::Dtype(d) => *d,
            _ => return Err(bad()),
        };
        Ok(Storage { key: key.clone(), dtype })
    }

    fn index(&self, id: Id) -> Result<usize, Step> {
        match self.objs[id] {
            Obj::Int(v) => usize::try_from(v).map_err(|_| msg(format!("a negative size, stride or offset ({v})"))),
            _ => Err(msg(format!("a size, stride or offset that is {}", self.what(id)))),
        }
    }

    fn indices(&self, id: Id) -> Result<Vec<usize>, Step> {
        let (Obj::Tuple(v) | Obj::List(v)) = &self.objs[id] else {
            return Err(msg(format!("a tensor size or stride that is {}", self.what(id))));
        };
        if v.len() > MAX_RANK {
            return Err(msg(format!("a tensor with {} dimensions (at most {MAX_RANK} are read)", v.len())));
        }
        v.iter().map(|&i| self.index(i)).collect()
    }

    /// A short description of an object, for messages.
    fn what(&self, id: Id) -> String {
        match &self.objs[id] {
            Obj::Global(g) => g.describe(),
            Obj::Tuple(_) => "a tuple".into(),
            Obj::List(_) => "a list".into(),
            Obj::Dict(_) => "a dict".into(),
            Obj::Storage(_) => "a storage".into(),
            Obj::Tensor(_) => "a tensor".into(),
            _ => describe(&self.objs[id]),
        }
    }

    fn push_obj(&mut self, o: Obj) -> Result<Id, Step> {
        if self.objs.len() >= MAX_OBJECTS {
            return Err(msg(format!("more than {MAX_OBJECTS} objects")));
        }
        self.objs.push(o);
        Ok(self.objs.len() - 1)
    }

    fn push(&mut self, o: Obj) -> Result<(), Step> {
        let id = self.push_obj(o)?;
        self.push_id(id)
    }

    fn push_id(&mut self, id: Id) -> Result<(), Step> {
        if self.stack.len() >= MAX_STACK {
            return Err(msg(format!("more than {MAX_STACK} values on the stack")));
        }
        self.stack.push(id);
        Ok(())
    }

    /// Values below the innermost MARK are out of reach until POP_MARK and friends, as in CPython.
    fn fence(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Id, Step> {
        if self.stack.len() <= self.fence() {
            return Err(underflow());
        }
        self.stack.pop().ok_or_else(underflow)
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Id>, Step> {
        if self.stack.len() < self.fence() + n {
            return Err(underflow());
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn top(&self) -> Result<Id, Step> {
        if self.stack.len() <= self.fence() {
            return Err(underflow());
        }
        self.stack.last().copied().ok_or_else(underflow)
    }

    fn pop_mark(&mut self) -> Result<Vec<Id>, Step> {
        let m = self.marks.pop().ok_or_else(|| msg("no MARK to close"))?;
        Ok(self.stack.split_off(m))
    }

    fn put(&mut self, i: u32) -> Result<(), Step> {
        let top = self.top()?;
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&i) {
            return Err(msg(format!("more than {MAX_MEMO} memo entries")));
        }
        self.memo.insert(i, top);
        Ok(())
    }

    fn get(&mut self, i: u32) -> Result<(), Step> {
        let id = *self.memo.get(&i).ok_or_else(|| msg(format!("memo entry {i} was never stored")))?;
        self.push_id(id)
    }

    fn list_mut(&mut self, id: Id) -> Result<&mut Vec<Id>, Step> {
        match &mut self.objs[id] {
            Obj::List(v) => Ok(v),
            _ => Err(msg("appending to something that is not a list")),
        }
    }

    fn dict_mut(&mut self, id: Id) -> Result<&mut Vec<(Id, Id)>, Step> {
        match &mut self.objs[id] {
            Obj::Dict(v) => Ok(v),
            _ => Err(msg("setting an item of something that is not a dict")),
        }
    }

    /// Walks the result depth-first in insertion order, naming each leaf by its dotted path.
    fn flatten(&self, id: Id, name: String, depth: usize, out: &mut Flat) -> Result<()> {
        let cx = self.cx;
        if depth > MAX_NESTING {
            return Err(
                cx.err(format!("`{name}` is nested more than {MAX_NESTING} levels deep, or contains itself"), RESAVE)
            );
        }
        if out.budget == 0 {
            return Err(
                cx.err(format!("holds more than {VISIT_BUDGET} values (counting shared ones each time)"), RESAVE)
            );
        }
        out.budget -= 1;
        let join = |key: &str| if name.is_empty() { key.to_string() } else { format!("{name}.{key}") };
        match &self.objs[id] {
            Obj::Dict(items) if !items.is_empty() => {
                for &(k, v) in items {
                    let key = match &self.objs[k] {
                        Obj::Str(s) => s.clone(),
                        Obj::Int(i) => i.to_string(),
                        _ => {
                            return Err(cx.err(
                                format!("`{name}` has a key that is {}, not a string or integer", self.what(k)),
                                RESAVE,
                            ))
                        }
                    };
                    self.flatten(v, join(&key), depth + 1, out)?;
                }
            }
            Obj::List(items) | Obj::Tuple(items) if !items.is_empty() => {
                for (i, &v) in items.iter().enumerate() {
                    self.flatten(v, join(&i.to_string()), depth + 1, out)?;
                }
            }
            Obj::Tensor(t) => out.tensors.push((name, (**t).clone())),
            // An empty top-level dict is an empty checkpoint, not an entry.
            Obj::Dict(_) if depth == 0 => {}
            o => out.other.push((name, describe(o))),
        }
        Ok(())
    }
}

/// Errors inside an opcode: `Msg` gets the opcode and byte position added, `Err` is final.
enum Step {
    Msg(String),
    Err(LoadError),
}

fn msg(m: impl Into<String>) -> Step {
    Step::Msg(m.into())
}

fn underflow() -> Step {
    msg("stack underflow")
}

fn op_hex(op: u8) -> String {
    format!("0x{op:02x}")
}

fn pairs(items: Vec<Id>) -> Result<Vec<(Id, Id)>, Step> {
    if !items.len().is_multiple_of(2) {
        return Err(msg("an odd number of keys and values"));
    }
    Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
}

/// The pickle bytes, read forward; reads past the end fail.
struct Input<'d> {
    data: &'d [u8],
    pos: usize,
}

impl<'d> Input<'d> {
    fn take(&mut self, n: usize) -> Result<&'d [u8], Step> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let end = end.ok_or_else(|| msg("the pickle ends inside its argument"))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], Step> {
        let mut a = [0; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, Step> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, Step> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, Step> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, Step> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// GLOBAL's newline-terminated arguments.
    fn line(&mut self) -> Result<String, Step> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&c| c == b'\n').ok_or_else(|| msg("the pickle ends inside a global's name"))?;
        self.pos += n + 1;
        Ok(String::from_utf8_lossy(&rest[..n]).into_owned())
    }
}

/// A plain value as `other_entries` reports it.
fn describe(o: &Obj) -> String {
    match o {
        Obj::None => "None".into(),
        Obj::Bool(b) => format!("bool {b}"),
        Obj::Int(i) => format!("int {i}"),
        Obj::BigInt(n) => format!("int ({n} bytes)"),
        Obj::Float(f) => format!("float {f:?}"),
        Obj::Str(s) if s.chars().count() > 80 => {
            format!("str {:?}... ({} chars)", s.chars().take(80).collect::<String>(), s.chars().count())
        }
        Obj::Str(s) => format!("str {s:?}"),
        Obj::Bytes(n) => format!("bytes ({n})"),
        // Non-empty containers are flattened, never described.
        Obj::Tuple(_) => "empty tuple".into(),
        Obj::List(_) => "empty list".into(),
        Obj::Dict(_) => "empty dict".into(),
        Obj::Global(g) => g.describe(),
        Obj::Storage(s) => format!("storage `{}` of {}", s.key, s.dtype.name()),
        Obj::Tensor(_) => "tensor".into(),
    }
}
