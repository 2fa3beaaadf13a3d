//! Load time of a policy (open + upload every weight, waiting until the device has them) against
//! the time to read the same weight files once, sequentially, both from a cold page cache (the
//! files' pages dropped first, in this same run) and then warm. Not criterion: one load of the full
//! geometry moves 5.6 GB.
//!
//!   cargo bench --bench load                                    the `small` preset (synthesized once)
//!   WORLDTOKENS_BENCH_PACKAGE=policy.wt.safetensors cargo bench --bench load
//!
//! Cold means the files' pages are flushed and dropped from the page cache before each cold
//! measurement (`fsync`, then `posix_fadvise(POSIX_FADV_DONTNEED)`; Linux only), and the run prints
//! how much of the files was still resident afterwards (`mincore`), so a cold number says how cold
//! it was. No root or `drop_caches` needed.

use std::path::{Path, PathBuf};
use std::time::Instant;
use worldtokens::engine::{DeviceOptions, Engine};
use worldtokens::loader::package::read_through;
use worldtokens::loader::writer::StoreDtype;
use worldtokens::loader::Package;
use worldtokens::models::policy::Policy;
use worldtokens::models::tools::presets::{preset, synth_package};

/// Flush `files` and ask the kernel to drop their pages from the page cache.
#[cfg(target_os = "linux")]
fn evict(files: &[PathBuf]) -> bool {
    use std::os::fd::AsRawFd;
    for f in files {
        let file = std::fs::File::open(f).unwrap();
        file.sync_all().unwrap(); // dirty pages (a package just synthesized) cannot be dropped
                                  // SAFETY: a valid open descriptor; offset 0 and length 0 mean the whole file.
        let rc = unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        assert_eq!(rc, 0, "posix_fadvise({}) failed: {rc}", f.display());
    }
    true
}

#[cfg(not(target_os = "linux"))]
fn evict(_: &[PathBuf]) -> bool {
    false
}

/// The fraction of the files' pages in the page cache now (mapping a file does not read it).
#[cfg(target_os = "linux")]
fn resident(files: &[PathBuf]) -> f64 {
    use std::os::fd::AsRawFd;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize;
    let (mut pages, mut cached) = (0usize, 0usize);
    for f in files {
        let file = std::fs::File::open(f).unwrap();
        let len = file.metadata().unwrap().len() as usize;
        if len == 0 {
            continue;
        }
        let n = len.div_ceil(page);
        let mut vec = vec![0u8; n];
        // SAFETY: a read-only shared mapping of a whole open file, unmapped below; mincore writes
        // one byte per page of it into `vec`, which has that many.
        unsafe {
            let p = libc::mmap(std::ptr::null_mut(), len, libc::PROT_READ, libc::MAP_SHARED, file.as_raw_fd(), 0);
            assert_ne!(p, libc::MAP_FAILED, "mmap {}", f.display());
            assert_eq!(libc::mincore(p, len, vec.as_mut_ptr()), 0, "mincore {}", f.display());
            libc::munmap(p, len);
        }
        pages += n;
        cached += vec.iter().filter(|&&b| b & 1 != 0).count();
    }
    cached as f64 / pages.max(1) as f64
}

#[cfg(not(target_os = "linux"))]
fn resident(_: &[PathBuf]) -> f64 {
    f64::NAN
}

/// Open the package and upload every weight, waiting until the device has them: seconds.
fn load(e: &Engine, path: &Path) -> f64 {
    let t = Instant::now();
    let package = Package::open(path).unwrap();
    let dtype = Policy::runtime_dtype(&package, None).unwrap();
    let policy = Policy::from_package(e, package, dtype).unwrap();
    e.finish_uploads().unwrap();
    let s = t.elapsed().as_secs_f64();
    drop(policy);
    s
}

/// Read the files once: (seconds, bytes).
fn read(files: &[PathBuf]) -> (f64, u64) {
    let t = Instant::now();
    let bytes = read_through(files).unwrap();
    (t.elapsed().as_secs_f64(), bytes)
}

fn main() {
    let path = match std::env::var_os("WORLDTOKENS_BENCH_PACKAGE") {
        Some(p) => PathBuf::from(p),
        None => {
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/bench-models/preset-small");
            if !dir.exists() {
                std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
                synth_package(&preset("small").unwrap(), &dir, 0, StoreDtype::BF16, &mut |_, _| {}).unwrap();
            }
            dir
        }
    };
    let software = std::env::var("WORLDTOKENS_BENCH_SOFTWARE").is_ok_and(|v| v != "0");
    let e = Engine::new(&DeviceOptions { software, ..Default::default() }).unwrap();
    eprintln!("adapter: {}", e.gpu.describe());
    let files = Package::open(&path).unwrap().weight_files();

    let (read_cold, load_cold, left) = if evict(&files) {
        let before_read = resident(&files);
        let (read_cold, _) = read(&files);
        evict(&files);
        let before_load = resident(&files);
        (Some(read_cold), Some(load(&e, &path)), before_read.max(before_load))
    } else {
        eprintln!("cannot drop the page cache on this system: warm numbers only");
        (None, None, f64::NAN)
    };
    let load_warm = load(&e, &path);
    let (read_warm, bytes) = read(&files);
    println!("{}: {:.2} GB of weight files", path.display(), bytes as f64 / 1e9);
    if let (Some(r), Some(l)) = (read_cold, load_cold) {
        println!(
            "cold (page cache dropped, ≤ {:.1}% of the files still resident): load {l:.2} s, read {r:.2} s: load / read = {:.2}",
            100.0 * left,
            l / r
        );
    }
    println!("warm: load {load_warm:.2} s, read {read_warm:.2} s: load / read = {:.2}", load_warm / read_warm);
}
