//! The tuner (`engine/src/tuner.rs`) on the test adapter: a shape is measured once, its choice is
//! one of the candidates that agreed with the reference, the result of the chosen kernel matches
//! the f64 CPU reference, and the choice is cached on disk per adapter and build: a second engine
//! reads back the kernel and timings that were measured instead of measuring, a file of another
//! driver is refused, `Force` measures again, `Off` neither reads nor writes, and a corrupt file is
//! reported and replaced. Only an adapter that offers no timestamps skips. A weight beyond f16's range, or stored in f32, never
//! meets the f16 paths.

mod common;

use common::{assert_close, Setup};
use std::path::{Path, PathBuf};
use worldtokens_engine::kernels::{self, Attention, Mask};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::{reference, Autotune, DType, Engine, TuningReport};

fn engine(mode: Autotune, cache: Option<&Path>) -> Engine {
    let opts = worldtokens_engine::DeviceOptions {
        autotune: Some(mode),
        tuning_cache: cache.map(Path::to_path_buf),
        ..Setup::Features.options()
    };
    Engine::new(&opts).expect("GPU tests need an adapter")
}

fn folder(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wt-tuner-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// One GEMM (M × K by N × K, bf16 weights) through `kernels::linear`, checked against the f64
/// reference with the half paths' bound (the tuner may pick one): 2.3e-3·Σ|x·w|, plus f32's.
fn gemm(e: &Engine, (m, k, n): (usize, usize, usize), wdt: DType, big: Option<f32>) {
    let mut rng = SplitMix64::new((m * k * n) as u64);
    let x = rng.vec(m * k, 1.0);
    let mut w: Vec<f32> = rng.vec(n * k, 0.5).into_iter().map(|v| wdt.round(v)).collect();
    if let Some(v) = big {
        w[k + 1] = v;
    }
    let xt = e.upload("x", &[m, k], &x).unwrap();
    let wt = e.upload_weight("w", &[n, k], wdt, &w).unwrap();
    let yt = e.zeros("y", &[m, n]).unwrap();
    e.poison(&yt).unwrap();
    let mut rec = e.recorder();
    kernels::Linear::new(&xt, &wt, &yt).record(&mut rec).unwrap();
    rec.finish().unwrap().run().unwrap();
    let got = e.read(&yt).unwrap();
    let want = reference::linear(&x, &w, None, m, k, n, kernels::Activation::None);
    let mag: Vec<f64> = (0..m * n)
        .map(|i| (0..k).map(|j| (x[(i / n) * k + j] as f64 * w[(i % n) * k + j] as f64).abs()).sum())
        .collect();
    assert_close("tuned GEMM", &got, &want, |i| 2.5e-3 * mag[i] + 1e-6);
}

/// Whether the tuner can measure here. Only an adapter that does not offer timestamps may skip
/// (a software adapter in CI offers them): one that offers them and a tuner that lost them fails.
fn measures(e: &Engine) -> bool {
    let offered = e.gpu.adapter_features.contains(worldtokens_engine::wgpu::Features::TIMESTAMP_QUERY);
    assert_eq!(
        e.caps.timestamps, offered,
        "the adapter offers timestamps, so the Features configuration must use them"
    );
    if !offered {
        eprintln!("skipped: {} offers no timestamps, so nothing is measured", e.gpu.info.name);
    }
    offered
}

fn gemm_entries(r: &TuningReport) -> Vec<(usize, usize, usize, bool, bool)> {
    r.gemms.iter().map(|(s, c)| (s.m, s.n, s.k, s.half_ok, c.cached)).collect()
}

#[test]
fn a_shape_is_measured_once_and_cached_per_adapter() {
    let dir = folder("cache");
    let shape = (70, 45, 37);
    let measured = {
        let e = engine(Autotune::On, Some(&dir));
        if !measures(&e) {
            return;
        }
        gemm(&e, shape, DType::BF16, None);
        gemm(&e, shape, DType::BF16, None);
        let r = e.tuning_report();
        assert_eq!(r.measured, 1, "the same shape is measured once");
        assert_eq!(gemm_entries(&r), vec![(70, 37, 45, true, false)]);
        let choice = &r.gemms[0].1;
        let names: Vec<&str> = choice.timings.iter().map(|t| t.kernel.as_str()).collect();
        assert_eq!(&names[..2], ["register", "simt"], "the reference first, then the SIMT path");
        assert_eq!(names.contains(&"simt16"), e.caps.f16, "the f16 path is a candidate exactly where f16 is");
        for t in &choice.timings {
            let us = t.result.as_ref().unwrap_or_else(|e| panic!("{} was not eligible: {e}", t.kernel));
            assert!(us.is_finite() && *us > 0.0, "{}: {us} µs", t.kernel);
        }
        assert!(names.contains(&choice.kernel.name().as_str()));
        assert!(r.save_error.is_none(), "{:?}", r.save_error);
        let file = r.file.expect("a cache file");
        let text = std::fs::read_to_string(&file).unwrap();
        assert!(text.starts_with("worldtokens-kernel-choices 1\n"), "{text}");
        assert!(text.contains(&e.gpu.info.name), "the file names its adapter:\n{text}");
        assert!(text.contains("gemm m=70 n=37 k=45 wdt=bf16 glu=0 batches=1 half=1 -> "), "{text}");
        choice.clone()
    };
    // A second engine (Auto) reads the choice instead of measuring: the same kernel and timings.
    let e = engine(Autotune::Auto, Some(&dir));
    gemm(&e, shape, DType::BF16, None);
    let r = e.tuning_report();
    assert_eq!((r.measured, gemm_entries(&r)), (0, vec![(70, 37, 45, true, true)]), "{:?}", r.note);
    assert!(r.note.is_none(), "{:?}", r.note);
    let read = &r.gemms[0].1;
    assert_eq!(read.kernel, measured.kernel, "the cache gives back the kernel that was measured");
    let names_read: Vec<_> = read.timings.iter().map(|t| t.kernel.clone()).collect();
    let names_measured: Vec<_> = measured.timings.iter().map(|t| t.kernel.clone()).collect();
    assert_eq!(names_read, names_measured);
    for (r, m) in read.timings.iter().zip(&measured.timings) {
        if let (Ok(a), Ok(b)) = (&r.result, &m.result) {
            assert!((a - b).abs() <= 0.005 + 1e-6 * b, "{}: {a} µs read back, {b} µs measured", m.kernel);
        }
    }
    // A file written under another driver is not used: noted, and measured again.
    let file = r.file.clone().unwrap();
    let ours = std::fs::read_to_string(&file).unwrap();
    let driver_line = ours.lines().find(|l| l.starts_with("# driver ")).expect("the file names its driver").to_string();
    std::fs::write(&file, ours.replace(&driver_line, "# driver some-other-driver / 99.1")).unwrap();
    // (On: a software adapter measures only when told to, file or no file.)
    let e = engine(Autotune::On, Some(&dir));
    let note = e.tuning_report().note.expect("a note on the other driver's file");
    assert!(note.contains("another adapter, driver or engine build"), "{note}");
    gemm(&e, shape, DType::BF16, None);
    assert_eq!(e.tuning_report().measured, 1, "measured again, not taken from the other driver's file");
    // Force measures again; Off uses neither measurement nor file.
    let e = engine(Autotune::Force, Some(&dir));
    gemm(&e, shape, DType::BF16, None);
    assert_eq!(e.tuning_report().measured, 1);
    let before = std::fs::read_to_string(e.tuning_report().file.unwrap()).unwrap();
    let e = engine(Autotune::Off, Some(&dir));
    gemm(&e, (9, 20, 11), DType::BF16, None);
    let r = e.tuning_report();
    assert!(r.gemms.is_empty() && r.measured == 0 && r.file.is_none());
    let file = engine(Autotune::On, Some(&dir)).tuning_report().file.unwrap();
    assert_eq!(std::fs::read_to_string(&file).unwrap(), before, "Off wrote nothing");
    // A corrupt file is reported, measured around, and replaced by a valid one.
    std::fs::write(&file, before.replace(" -> ", " => ")).unwrap();
    let e = engine(Autotune::On, Some(&dir));
    let note = e.tuning_report().note.expect("a note on the corrupt file");
    assert!(note.contains("malformed"), "{note}");
    gemm(&e, shape, DType::BF16, None);
    assert_eq!(e.tuning_report().measured, 1);
    let e = engine(Autotune::Auto, Some(&dir));
    assert!(e.tuning_report().note.is_none());
    // No temporary file is left beside the cache.
    let names: Vec<_> = std::fs::read_dir(file.parent().unwrap()).unwrap().map(|d| d.unwrap().file_name()).collect();
    assert_eq!(names.len(), 1, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn weights_beyond_f16_or_in_f32_never_meet_the_f16_paths() {
    let e = engine(Autotune::On, None);
    if !measures(&e) {
        return;
    }
    gemm(&e, (66, 24, 19), DType::BF16, Some(70000.0));
    gemm(&e, (66, 24, 21), DType::F32, None);
    gemm(&e, (66, 24, 23), DType::F16, None);
    let r = e.tuning_report();
    let half: Vec<(usize, bool)> = r.gemms.iter().map(|(s, _)| (s.n, s.half_ok)).collect();
    assert_eq!(half, vec![(19, false), (21, false), (23, true)]);
    for (s, c) in &r.gemms {
        let names: Vec<&str> = c.timings.iter().map(|t| t.kernel.as_str()).collect();
        let has_half = names.iter().any(|n| *n == "simt16" || n.starts_with("coop"));
        assert_eq!(has_half, s.half_ok && e.caps.f16, "{s:?}: {names:?}");
    }
    // The counts behind it.
    let w = e.upload_weight("w", &[2, 3], DType::BF16, &[1.0, -7e4, 1e-6, 0.0, 65280.0, -3.0]).unwrap();
    if e.caps.f16 {
        let r = w.f16_range().unwrap();
        assert_eq!((r.beyond, r.subnormal), (1, 1), "{r:?}");
        assert!(!w.fits_f16());
    }
}

#[test]
fn attention_shapes_are_measured_and_the_choice_is_exact() {
    let e = engine(Autotune::On, None);
    if !measures(&e) {
        return;
    }
    let (sq, skv, heads, kv_heads, d) = (13, 29, 4, 2, 32);
    let mut rng = SplitMix64::new(5);
    let q = rng.vec(sq * heads * d, 1.0);
    let k = rng.vec(skv * kv_heads * d, 1.0);
    let v = rng.vec(skv * kv_heads * d, 1.0);
    let (qt, kt, vt) = (
        e.upload("q", &[sq, heads * d], &q).unwrap(),
        e.upload("k", &[skv, kv_heads * d], &k).unwrap(),
        e.upload("v", &[skv, kv_heads * d], &v).unwrap(),
    );
    let ot = e.zeros("o", &[sq, heads * d]).unwrap();
    e.poison(&ot).unwrap();
    let a = Attention { heads, kv_heads, head_dim: d, scale: 0.3, mask: Mask::default(), prep: None, kernel: None };
    let mut rec = e.recorder();
    kernels::attention(&mut rec, &a, &qt, &kt, &vt, &ot).unwrap();
    rec.finish().unwrap().run().unwrap();
    let want = reference::attention(&q, &k, &v, sq, skv, heads, kv_heads, d, 0.3, |_, _| true);
    common::assert_allclose("tuned attention", &e.read(&ot).unwrap(), &want, 1e-5, 1e-5);
    let r = e.tuning_report();
    assert_eq!(r.attention.len(), 1);
    let names: Vec<&str> = r.attention[0].1.timings.iter().map(|t| t.kernel.as_str()).collect();
    assert_eq!(names, ["rows", "flash"]);
    assert!(r.attention[0].1.timings.iter().all(|t| t.result.is_ok()), "{:?}", r.attention[0].1.timings);
}
