//! Issue 13 on the models' side: a source package's non-finite weights are refused at load by key
//! and element (a converted file was checked by convert); a package without statistics says so;
//! compile options are checked against the stated limits (an instruction length near 2⁶⁴ used to
//! overflow); a weight too large for one GPU buffer fails at load, naming the limit, before any
//! host conversion.

use std::io::Write;
use std::sync::Arc;
use std::time::{Duration, Instant};
use worldtokens_engine::DType;
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};
use worldtokens_loader::{Checkpoint, Package};
use worldtokens_models::layers::{Load, Weights};
use worldtokens_models::policy::{CompileOptions, Policy};
use worldtokens_test_support::engines::{engine, Setup};
use worldtokens_test_support::package;

#[test]
fn source_packages_refuse_non_finite_weights_at_load() {
    let e = engine(Setup::Features);
    let dir = package::package("nan-at-load");
    let file = dir.join("policy.safetensors");
    let ck = Checkpoint::open(&file).unwrap();
    let names: Vec<String> = ck.names().into_iter().map(str::to_string).collect();
    let key = "action_model.model.proj_out_2.weight";
    assert!(names.iter().any(|n| n == key));
    let specs: Vec<Spec> = names
        .iter()
        .map(|n| Spec { name: n.clone(), shape: ck.get(n).unwrap().shape.to_vec(), dtype: StoreDtype::F32 })
        .collect();
    let values: Vec<Vec<f32>> = names.iter().map(|n| ck.get(n).unwrap().to_f32().unwrap()).collect();
    drop(ck);
    std::fs::remove_file(&file).unwrap();
    let mut w = Writer::create(&file, specs, &[]).unwrap();
    for (n, mut v) in names.iter().zip(values) {
        if n == key {
            v[3] = f32::INFINITY;
        }
        w.write_next(&v).unwrap();
    }
    w.finish().unwrap();
    let msg = Policy::load(e, &dir, DType::F32).err().expect("a NaN weight must not load").to_string();
    assert!(msg.contains(key) && msg.contains("non-finite") && msg.contains("element 3"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_package_without_statistics_says_its_actions_stay_normalized() {
    let dir = package::baseline_package("no-stats-note");
    let p = Package::open(&dir).unwrap();
    assert!(p.statistics.is_none());
    assert!(p.notes.iter().any(|n| n.contains("no statistics file") && n.contains("normalized")), "{:?}", p.notes);
    let with = package::package("stats-no-note");
    assert!(!Package::open(&with).unwrap().notes.iter().any(|n| n.contains("no statistics file")));
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&with).unwrap();
}

#[test]
fn compile_options_are_checked_against_the_limits() {
    let e = engine(Setup::Features);
    let dir = package::baseline_package("compile-limits");
    let policy = Policy::load(e, &dir, DType::F32).unwrap();
    let base = CompileOptions::new(&[(96, 64), (64, 96)]);
    for (opts, says) in [
        (CompileOptions { max_instruction_tokens: usize::MAX, ..base.clone() }, "maximum instruction length"),
        (CompileOptions { max_instruction_tokens: 1 << 20, ..base.clone() }, "limit of 8192"),
        (CompileOptions { steps: Some(1 << 30), ..base.clone() }, "Euler steps"),
        (CompileOptions { steps: Some(0), ..base.clone() }, "must be positive"),
        (CompileOptions { view_sizes: vec![(100_000, 100_000); 2], ..base.clone() }, "16384 pixels a side"),
    ] {
        let msg = policy.compile(e, &opts).err().expect("refused").to_string();
        assert!(msg.contains(says), "{says}: {msg}");
    }
    assert!(policy.compile(e, &base).is_ok());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A safetensors file holding one f32 tensor of `shape` whose data is a hole (a sparse file).
fn sparse_safetensors(path: &std::path::Path, name: &str, shape: [usize; 2]) {
    let bytes = shape[0] as u64 * shape[1] as u64 * 4;
    let mut header = format!(
        "{{\"{name}\":{{\"dtype\":\"F32\",\"shape\":[{},{}],\"data_offsets\":[0,{bytes}]}}}}",
        shape[0], shape[1]
    );
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut f = std::fs::File::create(path).unwrap();
    f.write_all(&(header.len() as u64).to_le_bytes()).unwrap();
    f.write_all(header.as_bytes()).unwrap();
    f.set_len(8 + header.len() as u64 + bytes).unwrap();
}

#[test]
fn a_weight_beyond_the_buffer_limit_fails_at_load_naming_the_limit() {
    let e = engine(Setup::Features);
    let max = e.limits().max_buffer_size;
    if max > 16 << 30 {
        eprintln!("skipped: max_buffer_size {max} would need a sparse file of more than 32 GiB");
        return;
    }
    let dir = std::env::temp_dir().join(format!("wt-models-huge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("huge.safetensors");
    // Just over the limit in bf16 (the runtime dtype): twice that in the f32 file.
    let cols = 4096;
    let rows = (max / (cols as u64 * 2) + 1) as usize;
    sparse_safetensors(&file, "huge.weight", [rows, cols]);
    let ck = Arc::new(Checkpoint::open(&file).unwrap());
    for dtype in [DType::BF16, DType::F32] {
        let t = Instant::now();
        let msg = Load::new(e, &ck, dtype).matrix("huge.weight", &[rows, cols]).expect_err("refused").to_string();
        assert!(msg.contains("huge.weight") && msg.contains("max_buffer_size"), "{dtype:?}: {msg}");
        // Refused by its size, before gigabytes are converted and padded on the host (which takes
        // minutes): a generous liveness bound, not a timing.
        assert!(t.elapsed() < Duration::from_secs(60), "{dtype:?}: took {:?}", t.elapsed());
    }
    drop(ck);
    std::fs::remove_dir_all(&dir).unwrap();
}
