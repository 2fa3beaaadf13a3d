//! The tiled GEMM (`kernels::Linear` with a tiled `kernel`, engine/shaders/gemm_tiled.wgsl) against the f64 CPU reference,
//! in every configuration of `tests/common`, on shapes that are awkward for its tiles (M, N, K not
//! multiples of the tile or of BK = 16, K below one step, one row), with x and y strided views
//! whose padding holds NaN sentinels that must be neither read into a result nor written, and y
//! poisoned with NaN before each run. Every specialization (WDT × BIAS × ACT × ACCUM / GLU) of every
//! path the adapter can run is dispatched (each in one of the device configurations; every
//! configuration runs every path with every epilogue, see `covers`): the SIMT path, both geometries of the cooperative twin,
//! and the cooperative path itself where the adapter has cooperative matrices (not lavapipe).
//!
//! Tolerances:
//! * SIMT path: kernels.rs's GEMM bound, |err| ≤ 1e-5·Σ|x·w| + 1e-5·|y| + 1e-6 (f32 operands and
//!   accumulation; the reference uses the weights as stored).
//! * Cooperative path and its twin (f16 operands): the operands are rounded to f16, each by at most
//!   one f16 ulp relative, 2^-10 (WGSL leaves the rounding direction of an f32 → f16 conversion to
//!   the implementation, so not half an ulp), or by at most 2^-24 absolute below f16's normal range
//!   (2^-14). x is always rounded; W is rounded when stored in f32, exact in f16, and exact in
//!   bf16 within f16's normal range; an int8 weight enters as its integer (exact), its row scale
//!   multiplying the f32 sum, an int4 weight as integer × group scale, rounded. So each product moves by at most
//!   |x·w|·(2·2^-10 + 2^-20) + 2^-24·(|x| + |w|) (+ 2^-48), i.e. by 1.96e-3·|x·w| + 6e-8·(|x| + |w|),
//!   plus the f32 accumulation's 1e-5 of Σ|x·w|; the activations' slopes are at most 1.13 (GELU's
//!   largest, SiLU 1.10), so the bound is 2.3e-3·Σ|x·w| + 7e-8·Σ(|x| + |w|) + 1e-5·|y| + 1e-6.
//!   A gated unit's product act(g)·u carries both halves' bounds, e_g and e_u:
//!   1.13·e_g·|u| + |act(g)|·e_u + 1.13·e_g·e_u (+ 1e-5·|y|).
//! * The f16 SIMT path (`SimtHalf`) rounds the operands as above and also each product to f16:
//!   see `Rounding::OperandsAndProducts` for its bound.
//!   A bug that skips the rounding passes that bound, so the half paths are also held to the f32
//!   bound against a reference whose operands are rounded to f16 (to nearest even, as `half` and
//!   the shader's own rounding do; lavapipe's f32 → f16 conversion does the same).

mod common;

use common::{assert_close, config_name, each, each_device, Setup};
use worldtokens_engine::kernels::{self, Activation, Epilogue, GemmPath};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::tuning::GemmKernel;
use worldtokens_engine::{quant, reference, DType, Engine, Error, Recorder};
use worldtokens_test_support::strided::Strided;

/// What a path rounds, and so which bound of the module documentation holds it.
#[derive(Clone, Copy, Debug)]
enum Rounding {
    None,
    Operands,
    /// The f16 SIMT path also forms each product in f16: one more rounding of 2^-10 relative (so
    /// 3.4e-3·Σ|x·w| in all, with the activations' slope), and products below f16's range flushed
    /// (at most 2^-25 each: 3e-8·K).
    OperandsAndProducts,
    /// Against f16-rounded operands, only the products' rounding: 1.2e-3·Σ|x·w| + 3e-8·K.
    Products,
}

fn run(e: &Engine, f: impl FnOnce(&mut Recorder)) {
    let mut rec = e.recorder();
    f(&mut rec);
    rec.finish().expect("build graph").run().expect("run graph");
}

fn f16_round(v: f32) -> f32 {
    half::f16::from_f32(v).to_f32()
}

/// Every path this engine can run: the cooperative one only where the adapter has it.
fn paths(e: &Engine) -> Vec<GemmPath> {
    GemmPath::all_for(&e.caps)
}

/// One tiled GEMM against the reference. x is a view with `x_pad` NaN columns each side, y with 1.
/// With `ep.glu`, W and b hold 2N rows (gate | up).
fn check(
    e: &Engine,
    rng: &mut SplitMix64,
    path: GemmPath,
    (m, k, n): (usize, usize, usize),
    dtype: DType,
    x_pad: usize,
    (with_bias, ep): (bool, Epilogue),
) {
    let rows = if ep.glu { 2 * n } else { n };
    let x = rng.vec(m * k, 1.0);
    let raw = rng.vec(rows * k, 0.5);
    // The weights as the kernel reads them: rounded, or quantized (on upload) and dequantized.
    let w = quant::read_back(dtype, &raw, rows, k).unwrap();
    let b = rng.vec(rows, 0.5);
    let y0 = rng.vec(m * n, 1.0);
    let xt = Strided::new(e, "x", m, k, x_pad, &x);
    let wt = e.upload_weight("w", &[rows, k], dtype, &raw).unwrap();
    let bt = e.upload("b", &[rows], &b).unwrap();
    let yt = Strided::new(e, "y", m, n, 1, &y0);
    if !ep.accumulate {
        e.poison(&yt).unwrap();
    }
    let what = format!("{path:?} M={m} K={k} N={n} {} bias={with_bias} {ep:?} x_pad={x_pad}", dtype.name());
    run(e, |r| {
        kernels::Linear {
            bias: with_bias.then_some(&bt),
            epilogue: ep,
            kernel: Some(GemmKernel::Tiled(path)),
            ..kernels::Linear::new(&xt, &wt, &yt)
        }
        .record(r)
        .unwrap()
    });
    let got = e.read(&yt).unwrap();
    // One projection (weight rows `half` of W: 0 the layer or the gate, 1 the up projection):
    // its values and, per output, the bound on the error of its pre-activation sum, from
    // Σ|x·w| and Σ(|x| + |w|) (the module documentation).
    let projection = |x: &[f32], w: &[f32], half: usize, act: Activation, rounding: Rounding| {
        let (w, b) = (&w[half * n * k..(half + 1) * n * k], &b[half * n..(half + 1) * n]);
        let v = reference::linear(x, w, with_bias.then_some(b), m, k, n, act);
        let bound: Vec<f64> = (0..m * n)
            .map(|i| {
                let (r, c) = (i / n, i % n);
                let (p, s) = (0..k).fold((0.0, 0.0), |(p, s), j| {
                    let (a, v) = (x[r * k + j] as f64, w[c * k + j] as f64);
                    (p + (a * v).abs(), s + a.abs() + v.abs())
                });
                match rounding {
                    Rounding::None => 1e-5 * p + 1e-6,
                    Rounding::Operands => 2.3e-3 * p + 7e-8 * s + 1e-6,
                    Rounding::OperandsAndProducts => 3.4e-3 * p + 7e-8 * s + 3e-8 * k as f64 + 1e-6,
                    Rounding::Products => 1.2e-3 * p + 3e-8 * k as f64 + 1e-6,
                }
            })
            .collect();
        (v, bound)
    };
    // The reference and its bound for operands x, w whose rounding the bound must cover.
    let reference = |x: &[f32], w: &[f32], r: Rounding| -> (Vec<f64>, Vec<f64>) {
        if ep.glu {
            let (g, eg) = projection(x, w, 0, ep.act, r);
            let (u, eu) = projection(x, w, 1, Activation::None, r);
            let want: Vec<f64> = g.iter().zip(&u).map(|(g, u)| g * u).collect();
            // |act(g')·u' − act(g)·u| ≤ 1.13·e_g·|u| + |act(g)|·e_u + 1.13·e_g·e_u.
            let bound = (0..m * n)
                .map(|i| 1.13 * eg[i] * u[i].abs() + g[i].abs() * eu[i] + 1.13 * eg[i] * eu[i] + 1e-5 * want[i].abs())
                .collect();
            (want, bound)
        } else {
            let (mut want, e) = projection(x, w, 0, ep.act, r);
            if ep.accumulate {
                want.iter_mut().zip(&y0).for_each(|(w, y)| *w += *y as f64);
            }
            let bound = (0..m * n).map(|i| e[i] + 1e-5 * want[i].abs()).collect();
            (want, bound)
        }
    };
    let half = path != GemmPath::Simt;
    let products = path == GemmPath::SimtHalf;
    let rounding = match (half, products) {
        (false, _) => Rounding::None,
        (true, false) => Rounding::Operands,
        (true, true) => Rounding::OperandsAndProducts,
    };
    let (want, bound) = reference(&x, &w, rounding);
    assert_close(&what, &got, &want, |i| bound[i]);
    if half {
        // int8 weights are staged as their integers (exact in f16) and scaled after the sum in
        // f32, so only x is rounded; int4 weights are staged as integer × scale, rounded.
        let w16: Vec<f32> = if dtype == DType::Int8 { w.clone() } else { w.iter().map(|&v| f16_round(v)).collect() };
        let x16: Vec<f32> = x.iter().map(|&v| f16_round(v)).collect();
        let exact = if products { Rounding::Products } else { Rounding::None };
        let (want16, bound16) = reference(&x16, &w16, exact);
        assert_close(&format!("{what} (f16 operands)"), &got, &want16, |i| bound16[i]);
    }
    yt.assert_padding_untouched(e, &what);
    xt.assert_padding_untouched(e, &what);
}

/// Shapes around the tiles (SIMT 128 × 64, twins 64 × 64 and 32 × 32, BK 16): M and N a little
/// past a tile, below one, at one; K not a multiple of 16 or of 8, below one step, several steps.
const SHAPES: [(usize, usize, usize); 8] = [
    (67, 133, 75),
    (130, 40, 257),
    (129, 16, 64),
    (1, 7, 3),
    (64, 24, 65),
    (33, 1030, 31),
    (200, 9, 130),
    (70, 100, 96),
];

const EPILOGUES: usize = 30;

/// The (bias, epilogue) of each of the 30 BIAS × ACT × (overwrite, ACCUM, GLU) specializations.
fn epilogue(i: usize) -> (bool, Epilogue) {
    let act = Activation::ALL[i % 5];
    let bias = (i / 5) % 2 == 1;
    let (accumulate, glu) = [(false, false), (true, false), (false, true)][(i / 10) % 3];
    (bias, Epilogue { act, accumulate, glu })
}

/// The device configurations' order, for spreading the specializations over them.
fn config_index(e: &Engine) -> usize {
    let name = config_name(e);
    [Setup::Features, Setup::Fallback, Setup::Unchecked, Setup::Cooperative]
        .iter()
        .position(|s| s.name() == name)
        .expect("a device setup")
}

/// Whether the tests dispatch (path, dtype, epilogue) in this configuration. Every configuration
/// runs every (path, epilogue) pair, with one dtype that cycles with the epilogue, the path and
/// the configuration, so across the three device configurations each (path, dtype, epilogue)
/// triple runs exactly once (a tiled specialization is a slow compile on llvmpipe: the full
/// product in each configuration took most of a cold CI's test time). A path the fallback lacks
/// (it has no f16) gives its share to `features`, which runs two dtypes of it.
///
/// The cooperative configuration (a run of its own, on an adapter with cooperative matrices)
/// runs only the cooperative path, every epilogue once with the dtype cycling: its compiles are
/// the slow ones under emulation, and the other paths are the three device configurations'.
fn covers(e: &Engine, (pi, path): (usize, GemmPath), di: usize, i: usize) -> bool {
    let turn = |ci: usize| (i + pi + ci) % 3 == di;
    let ci = config_index(e);
    if ci == 3 {
        return matches!(path, GemmPath::Coop { .. }) && i % 3 == di;
    }
    let in_fallback = GemmPath::all_for(&common::engine(Setup::Fallback).caps).contains(&path);
    turn(ci) || (ci == 0 && !in_fallback && turn(1))
}

#[test]
fn every_specialization_matches_reference() {
    // Paths are forced here: the hardware-kernels configuration would only repeat `features`.
    each_device(|e| {
        let mut rng = SplitMix64::new(31);
        for (pi, path) in paths(e).into_iter().enumerate() {
            let mut case = 0;
            for (di, dtype) in [DType::F32, DType::F16, DType::BF16].into_iter().enumerate() {
                for i in 0..EPILOGUES {
                    if covers(e, (pi, path), di, i) {
                        let shape = SHAPES[case % SHAPES.len()];
                        // Pad 3 (x rows unaligned) and 4 alternate.
                        check(e, &mut rng, path, shape, dtype, 3 + case % 2, epilogue(i));
                    }
                    case += 1;
                }
            }
        }
    });
}

#[test]
fn every_shape_on_every_path() {
    // Each shape with each dtype on each path, with an epilogue `every_specialization` runs in
    // this configuration (so no specialization is compiled for this test alone); paths are
    // forced, so the hardware-kernels configuration would only repeat `features`.
    each_device(|e| {
        let mut rng = SplitMix64::new(32);
        for (pi, path) in paths(e).into_iter().enumerate() {
            // The cooperative configuration runs only its own path (`covers`).
            if config_index(e) == 3 && !matches!(path, GemmPath::Coop { .. }) {
                continue;
            }
            for (si, &shape) in SHAPES.iter().enumerate() {
                for (di, dtype) in [DType::F32, DType::F16, DType::BF16].into_iter().enumerate() {
                    let i = (0..EPILOGUES)
                        .map(|j| (7 * si + j) % EPILOGUES)
                        .find(|&i| covers(e, (pi, path), di, i))
                        .expect("every dtype has epilogues in every configuration");
                    check(e, &mut rng, path, shape, dtype, 2, epilogue(i));
                }
            }
        }
    });
}

/// Quantized shapes: int8 with K not a multiple of 8 or of BK; int4 with K a whole number of
/// groups but not of 128 where the group allows, M and N past a tile.
const QUANTIZED: [((usize, usize, usize), DType); 6] = [
    ((67, 133, 75), DType::Int8),
    ((130, 96, 65), DType::Int4 { group: 32 }),
    ((33, 192, 31), DType::Int4 { group: 64 }),
    ((70, 384, 96), DType::Int4 { group: 128 }),
    ((1, 1030, 3), DType::Int8),
    ((129, 160, 130), DType::Int4 { group: 32 }),
];

#[test]
fn quantized_weights_on_every_path() {
    // Every path with int8 and int4 weights (the three group sizes share a specialization: the
    // group is a parameter), each case with one epilogue `every_specialization` also compiles
    // for some dtype, cycling, so the bias, activation, ACCUM and GLU epilogues all meet a
    // quantized weight on every path in every configuration.
    each_device(|e| {
        let mut rng = SplitMix64::new(33);
        for path in paths(e) {
            if config_index(e) == 3 && !matches!(path, GemmPath::Coop { .. }) {
                continue;
            }
            for (ci, &(shape, dtype)) in QUANTIZED.iter().enumerate() {
                check(e, &mut rng, path, shape, dtype, 3 + ci % 2, epilogue((7 * ci + 3) % EPILOGUES));
            }
        }
    });
}

#[test]
fn caps_describe_the_adapter() {
    each(|e| {
        let c = e.caps;
        assert_eq!(c.f16, e.gpu.has(worldtokens_engine::wgpu::Features::SHADER_F16));
        if let Some(cm) = c.coop_f16 {
            assert!(cm == 16 || cm == 8, "coop size {cm}");
            assert!(c.f16 && c.subgroups, "cooperative path without f16 or subgroups");
        }
        if e.gpu.features.is_empty() {
            assert!(c.coop_f16.is_none() && !c.f16, "the fallback configuration kept {c:?}");
        }
        // Whatever the adapter reports (lavapipe: none, unless the emulation layer is loaded):
        // the path exists exactly where the device enabled the feature and lists an f16 × f16 →
        // f32 square of size 8 or 16.
        use worldtokens_engine::wgpu::{CooperativeScalarType as T, Features};
        let listed = e.gpu.coop_matrix.iter().any(|p| {
            p.m_size == p.n_size
                && p.n_size == p.k_size
                && [8, 16].contains(&p.m_size)
                && p.ab_type == T::F16
                && p.cr_type == T::F32
                && !p.saturating_accumulation
        });
        let enabled = e.gpu.has(Features::EXPERIMENTAL_COOPERATIVE_MATRIX | Features::SHADER_F16 | Features::SUBGROUP);
        assert_eq!(c.coop_f16.is_some(), listed && enabled, "{c:?} from {:?}", e.gpu.coop_matrix);
    });
    let fallback = common::engine(Setup::Fallback);
    assert!(!fallback.gpu.has(worldtokens_engine::wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX));
}

#[test]
fn refusals_are_errors() {
    each(|e| {
        let x = e.zeros("x", &[70, 20]).unwrap();
        let w = e.upload_weight("w", &[9, 20], DType::F16, &[0.0; 180]).unwrap();
        let y = e.zeros("y", &[70, 9]).unwrap();
        let mut rec = e.recorder();
        // A cooperative size the adapter does not list (lavapipe lists none).
        let missing = if e.caps.coop_f16 == Some(16) { 8 } else { 16 };
        let err = kernels::Linear {
            kernel: Some(GemmKernel::Tiled(GemmPath::Coop { cm: missing })),
            ..kernels::Linear::new(&x, &w, &y)
        }
        .record(&mut rec)
        .unwrap_err();
        assert!(matches!(err, Error::Limit(_)) && err.to_string().contains("cooperative"), "{err}");
        let err = kernels::Linear {
            kernel: Some(GemmKernel::Tiled(GemmPath::CoopTwin { cm: 12 })),
            ..kernels::Linear::new(&x, &w, &y)
        }
        .record(&mut rec)
        .unwrap_err();
        assert!(err.to_string().contains("12"), "{err}");
        let bad_y = e.zeros("y", &[70, 8]).unwrap();
        let err =
            kernels::Linear { kernel: Some(GemmKernel::Tiled(GemmPath::Simt)), ..kernels::Linear::new(&x, &w, &bad_y) }
                .record(&mut rec)
                .unwrap_err();
        assert!(err.to_string().contains("`y`"), "{err}");
        let bad_x = e.zeros("x", &[70, 21]).unwrap();
        let err =
            kernels::Linear { kernel: Some(GemmKernel::Tiled(GemmPath::Simt)), ..kernels::Linear::new(&bad_x, &w, &y) }
                .record(&mut rec)
                .unwrap_err();
        assert!(err.to_string().contains("21 columns"), "{err}");
        // A gated unit needs gate | up rows (9 is odd) and cannot accumulate.
        let glu = Epilogue { act: Activation::Silu, accumulate: false, glu: true };
        let err = kernels::Linear {
            epilogue: glu,
            kernel: Some(GemmKernel::Tiled(GemmPath::Simt)),
            ..kernels::Linear::new(&x, &w, &y)
        }
        .record(&mut rec)
        .unwrap_err();
        assert!(err.to_string().contains("even row count"), "{err}");
        let w2 = e.upload_weight("w", &[18, 20], DType::F16, &[0.0; 360]).unwrap();
        let err = kernels::Linear {
            epilogue: Epilogue { accumulate: true, ..glu },
            kernel: Some(GemmKernel::Tiled(GemmPath::Simt)),
            ..kernels::Linear::new(&x, &w2, &y)
        }
        .record(&mut rec)
        .unwrap_err();
        assert!(err.to_string().contains("cannot accumulate"), "{err}");
        assert!(rec.is_empty());
    });
}
