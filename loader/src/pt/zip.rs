//! The zip layer of a `.pt` file: the entries are *stored* (not compressed) and torch writes zero
//! sizes and CRCs into the local headers, putting the real ones in data descriptors, so the
//! archive is read from its central directory; ZIP64 is supported because checkpoints of more than
//! 4 GiB are common. CRCs are not checked: that would read every byte at open, and the bytes are
//! read lazily, straight from a memory mapping. Every offset and size is checked against the file.

use super::problem::{Cx, Problem, CORRUPT, RESAVE};
use crate::error::Result;
use std::collections::HashMap;

pub(super) const EOCD_LEN: usize = 22;
/// A checkpoint has one record per storage; the largest models have ~1e5.
const MAX_RECORDS: u64 = 1 << 22;
const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOCATOR_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;

/// A zip entry: where its bytes are in the file.
#[derive(Clone, Copy, Debug)]
pub(super) struct Record {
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

/// The archive's entries by name, read from its central directory (ZIP64 included), each checked
/// to lie inside the file.
pub(super) fn read_zip(cx: &Cx, map: &[u8]) -> Result<HashMap<String, Record>> {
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

/// The bytes of the stored (uncompressed, unencrypted) record `name`.
pub(super) fn record_bytes<'m>(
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
