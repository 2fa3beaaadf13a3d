//! Load time of a policy (open + upload every weight, waiting until the device has them) against
//! the time to read the same weight files once, sequentially. Not criterion: one load of the full
//! geometry moves 5.6 GB.
//!
//!   cargo bench --bench load                                    the `small` preset (synthesized once)
//!   WORLDTOKENS_BENCH_PACKAGE=policy.wt.safetensors cargo bench --bench load
//!
//! Run it twice for a warm page cache, or drop the caches first (as root:
//! `sync; echo 3 > /proc/sys/vm/drop_caches`) for the cold, from-disk numbers.

use std::path::PathBuf;
use std::time::Instant;
use worldtokens::engine::{DeviceOptions, Engine};
use worldtokens::loader::package::read_through;
use worldtokens::loader::writer::StoreDtype;
use worldtokens::loader::Package;
use worldtokens::models::policy::Policy;
use worldtokens::models::presets::{preset, synth_package};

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
    let t = Instant::now();
    let package = Package::open(&path).unwrap();
    let files = package.weight_files();
    let dtype = Policy::runtime_dtype(&package, None).unwrap();
    let policy = Policy::from_package(&e, package, dtype).unwrap();
    e.finish_uploads().unwrap();
    let load = t.elapsed().as_secs_f64();
    drop(policy);
    let t = Instant::now();
    let bytes = read_through(&files).unwrap();
    let read = t.elapsed().as_secs_f64();
    println!(
        "{}: load {load:.2} s, read {read:.2} s ({:.2} GB): load / read = {:.2}",
        path.display(),
        bytes as f64 / 1e9,
        load / read
    );
}
