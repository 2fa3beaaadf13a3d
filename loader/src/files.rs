//! Reading and writing files that come from, or go next to, the user's: every file read is a
//! regular file read with a stated cap (a device such as `/dev/zero` or a FIFO is refused instead
//! of read forever or waited on), every path a package file names stays inside the package, and
//! every file written goes first to a temporary file of a unique name created with `create_new`
//! (so no file of the user's is ever truncated, reused or deleted) that is linked into place only
//! if nothing is there.

use std::fs::File;
use std::hash::{BuildHasher, Hasher};
use std::io::{self, Read};
use std::path::{Component, Path, PathBuf};

fn invalid(m: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, m)
}

/// Open `path` for reading if it is a regular file (symlinks followed); a folder, FIFO, socket or
/// device is refused without opening it (opening a FIFO would wait for a writer).
pub fn open_regular(path: &Path) -> io::Result<(File, u64)> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        let kind = if meta.is_dir() { "a folder" } else { "not a regular file (a device, FIFO or socket)" };
        return Err(invalid(format!("{kind}; give a regular file")));
    }
    let file = File::open(path)?;
    // Checked again on the open file: the path may have been swapped in between.
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(invalid("not a regular file; give a regular file".into()));
    }
    Ok((file, meta.len()))
}

/// The whole of a regular file of at most `max` bytes. Reads at most `max + 1` bytes whatever the
/// file claims, so a file that grows while read is refused too.
pub fn read_capped(path: &Path, max: u64) -> io::Result<Vec<u8>> {
    let (file, len) = open_regular(path)?;
    let too_big = |n: u64| invalid(format!("{n} bytes or more, over the limit of {max} bytes for this kind of file"));
    if len > max {
        return Err(too_big(len));
    }
    let mut out = Vec::new();
    out.try_reserve_exact(len as usize).map_err(|_| invalid(format!("cannot allocate {len} bytes to read it")))?;
    file.take(max + 1).read_to_end(&mut out)?;
    if out.len() as u64 > max {
        return Err(too_big(out.len() as u64));
    }
    Ok(out)
}

/// A capped regular file as UTF-8 text.
pub fn read_text(path: &Path, max: u64) -> io::Result<String> {
    String::from_utf8(read_capped(path, max)?).map_err(|_| invalid("not UTF-8 text".into()))
}

/// The file `name` of the package folder `dir`, when it exists. `name` comes from a package file
/// (a shard index, `policy_config.json`), so it must be a relative path of plain components (no
/// `..`, no root), resolve (symlinks followed) inside `dir`, and be a regular file. One exception
/// for the Hugging Face cache, whose snapshot folders `…/snapshots/<rev>/` hold symlinks into the
/// repository's `…/blobs/`: those resolve there. Errors are messages without the path.
pub fn package_file(dir: &Path, name: &str) -> Result<Option<PathBuf>, String> {
    let rel = Path::new(name);
    let plain = !name.is_empty() && rel.components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if !plain {
        return Err(format!(
            "names `{name}`, which is not a file inside the package (absolute paths and `..` are refused)"
        ));
    }
    let path = dir.join(rel);
    if std::fs::symlink_metadata(&path).is_err() {
        return Ok(None);
    }
    let resolved =
        std::fs::canonicalize(&path).map_err(|e| format!("names `{name}`, which cannot be resolved ({e})"))?;
    let root = std::fs::canonicalize(dir).map_err(|e| format!("the package folder cannot be resolved ({e})"))?;
    let hf_blobs = root
        .parent()
        .filter(|p| p.file_name().is_some_and(|n| n == "snapshots"))
        .and_then(Path::parent)
        .map(|repo| repo.join("blobs"));
    let inside = resolved.starts_with(&root) || hf_blobs.is_some_and(|b| resolved.starts_with(b));
    if !inside {
        return Err(format!(
            "names `{name}`, which resolves to {} outside the package; keep the package's files inside its folder",
            resolved.display()
        ));
    }
    let meta = std::fs::metadata(&resolved).map_err(|e| format!("names `{name}`, which cannot be read ({e})"))?;
    if !meta.is_file() {
        return Err(format!("names `{name}`, which is not a regular file (a folder, device or FIFO)"));
    }
    Ok(Some(path))
}

/// A random 64-bit value for temporary names (the standard library's per-process random hash
/// keys, mixed with the time and a counter).
fn random_u64() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.write_u32(std::process::id());
    h.finish()
}

/// A temporary file beside a destination, `.<name>.wt-partial-<pid>-<random>`, created with
/// `create_new` (it cannot be anyone else's file) and removed when dropped unless persisted.
pub struct TempFile {
    path: PathBuf,
    persisted: bool,
}

impl TempFile {
    /// Create the temporary file for `dest` in `dest`'s folder; returns it and its open handle.
    pub fn beside(dest: &Path) -> io::Result<(TempFile, File)> {
        let name = dest.file_name().ok_or_else(|| invalid(format!("{} names no file", dest.display())))?;
        let dir = dest.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let mut last = None;
        for _ in 0..16 {
            let tmp = dir.join(format!(
                ".{}.wt-partial-{}-{:016x}",
                name.to_string_lossy(),
                std::process::id(),
                random_u64()
            ));
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&tmp) {
                Ok(f) => return Ok((TempFile { path: tmp, persisted: false }, f)),
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last = Some(e),
                Err(e) => return Err(e),
            }
        }
        Err(last.unwrap_or_else(|| invalid("no free temporary name".into())))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Put the (complete, synced) file at `dest`, which must not exist: a hard link, which fails
    /// rather than replace anything, then the temporary name goes. Where the file system has no
    /// hard links, a rename after checking that `dest` is still free.
    pub fn persist_new(mut self, dest: &Path) -> io::Result<()> {
        let exists = || io::Error::new(io::ErrorKind::AlreadyExists, "already exists; nothing was overwritten");
        match std::fs::hard_link(&self.path, dest) {
            Ok(()) => {
                self.persisted = true;
                let _ = std::fs::remove_file(&self.path);
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => Err(exists()),
            Err(_) if std::fs::symlink_metadata(dest).is_ok() => Err(exists()),
            Err(_) => {
                std::fs::rename(&self.path, dest)?;
                self.persisted = true;
                Ok(())
            }
        }
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if !self.persisted {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}
