//! The fused kernels against the f64 CPU reference, in every configuration, on awkward shapes
//! (M on both sides of the split-K bound and of the row blocks, K not a multiple of 8, strided x
//! on both read paths), outputs poisoned before each run:
//! * the GEMM with a norm prologue (LayerNorm with weight and bias, RMSNorm, AdaLN broadcast and
//!   per row, plain LayerNorm), and its finite flag;
//! * the gated GEMM (SwiGLU and GELU gates, with and without bias, with a fused norm);
//! * per-head RMSNorm + RoPE in one kernel (q and k heads with their own weights), and fused into
//!   attention (both routes: the flash kernel's staging, unsplit and with split keys, and
//!   rope-then-attention).
//!
//! Tolerance as kernels.rs's GEMM: |err| ≤ 1e-5·Σ|x̂·w| + 1e-5·|y| + 1e-6, where x̂ is the normed
//! input (f32 statistics, as the norm kernel); norm + RoPE ≤ 1e-5 absolute + 1e-5 relative.

mod common;

use common::{assert_allclose, assert_close, each, each_device, runs_variant};
use worldtokens_engine::kernels::{
    self, Activation, Attention, Epilogue, FiniteFlag, GemmPath, HeadNorm, Mask, Modulation, Norm, NormKind, QProj,
    QkPrep,
};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::tuning::AttentionKernel;
use worldtokens_engine::tuning::GemmKernel;
use worldtokens_engine::{reference, DType, Engine, Recorder};

fn run(e: &Engine, f: impl FnOnce(&mut Recorder)) {
    let mut rec = e.recorder();
    f(&mut rec);
    rec.finish().expect("build graph").run().expect("run graph");
}

/// Which norm a case fuses.
#[derive(Clone, Copy, Debug)]
enum Pre {
    None,
    LayerAffine,
    Rms,
    /// AdaLN with this many modulation rows (1 broadcasts).
    AdaLn(usize),
    LayerPlain,
}

/// y = epilogue(norm(x)·Wᵀ + b) in f64: the normed rows, then each output column (GLU: the gate
/// column times the up column).
#[allow(clippy::too_many_arguments)]
fn want(
    xn: &[f64],
    w: &[f32],
    b: Option<&[f32]>,
    (m, k, n): (usize, usize, usize),
    ep: Epilogue,
) -> (Vec<f64>, Vec<f64>) {
    let dot = |r: usize, row: usize| -> (f64, f64) {
        let (mut s, mut mag) = (0.0, 0.0);
        for j in 0..k {
            let t = xn[r * k + j] * w[row * k + j] as f64;
            s += t;
            mag += t.abs();
        }
        (s + b.map_or(0.0, |b| b[row] as f64), mag)
    };
    let (mut y, mut mags) = (vec![0.0; m * n], vec![0.0; m * n]);
    for r in 0..m {
        for c in 0..n {
            let (g, mg) = dot(r, c);
            let mut v = ep.act.apply(g);
            let mut mag = mg;
            if ep.glu {
                let (u, mu) = dot(r, n + c);
                mag = mg * u.abs().max(1.0) + mu * v.abs().max(1.0);
                v *= u;
            }
            y[r * n + c] = v;
            mags[r * n + c] = mag;
        }
    }
    (y, mags)
}

#[allow(clippy::too_many_arguments)]
fn check(
    e: &Engine,
    rng: &mut SplitMix64,
    (m, k, n): (usize, usize, usize),
    dtype: DType,
    pad: usize,
    pre: Pre,
    bias: bool,
    ep: Epilogue,
) {
    check_on(e, rng, (m, k, n), dtype, pad, pre, bias, ep, None)
}

/// [`check`] on the engine's GEMM, or with `path` on the tiled kernel's.
#[allow(clippy::too_many_arguments)]
fn check_on(
    e: &Engine,
    rng: &mut SplitMix64,
    (m, k, n): (usize, usize, usize),
    dtype: DType,
    pad: usize,
    pre: Pre,
    bias: bool,
    ep: Epilogue,
    path: Option<GemmPath>,
) {
    let rows_w = if ep.glu { 2 * n } else { n };
    // Large means so a one-pass variance would lose digits.
    let x: Vec<f32> = rng.vec(m * k, 2.0).into_iter().map(|v| v + 3.0).collect();
    let w: Vec<f32> = rng.vec(rows_w * k, 0.5).into_iter().map(|v| dtype.round(v)).collect();
    let b = rng.vec(rows_w, 0.5);
    let (nw, nb) = (rng.vec(k, 1.0), rng.vec(k, 1.0));
    let groups = if let Pre::AdaLn(g) = pre { g } else { 1 };
    let md = rng.vec(groups * 2 * k, 0.5);

    let wide = e.zeros("x", &[m, k + 2 * pad]).unwrap();
    e.poison(&wide).unwrap();
    let xt = wide.slice_cols(pad, k).unwrap();
    e.write(&xt, &x).unwrap();
    let wt = e.upload_weight("w", &[rows_w, k], dtype, &w).unwrap();
    let bt = e.upload("b", &[rows_w], &b).unwrap();
    let (nwt, nbt) = (e.upload("nw", &[k], &nw).unwrap(), e.upload("nb", &[k], &nb).unwrap());
    let mdt = e.upload("md", &[groups, 2 * k], &md).unwrap();
    let (scale, shift) = (mdt.slice_cols(0, k).unwrap(), mdt.slice_cols(k, k).unwrap());
    let flags = e.zeros("flags", &[1, 2]).unwrap();
    let y = e.zeros("y", &[m, n]).unwrap();
    e.poison(&y).unwrap();

    let layer = |kind, weight, bias, modulation| Norm { kind, eps: 1e-5, weight, bias, modulation };
    let norm = match pre {
        Pre::None => None,
        Pre::LayerAffine => Some(layer(NormKind::Layer, Some(&nwt), Some(&nbt), None)),
        Pre::Rms => Some(layer(NormKind::Rms, Some(&nwt), None, None)),
        Pre::AdaLn(_) => Some(layer(NormKind::Layer, None, None, Some(Modulation { scale: &scale, shift: &shift }))),
        Pre::LayerPlain => Some(layer(NormKind::Layer, None, None, None)),
    };
    let what = format!("M={m} K={k} N={n} {} pad={pad} {pre:?} bias={bias} {ep:?} {path:?}", dtype.name());
    run(e, |r| {
        let bias = bias.then_some(&bt);
        let flag = Some(FiniteFlag { flags: &flags, slot: 1 });
        match (&norm, path) {
            (None, None) => {
                kernels::Linear { bias, epilogue: ep, ..kernels::Linear::new(&xt, &wt, &y) }.record(r).unwrap()
            }
            (Some(nm), None) => {
                kernels::Linear { bias, norm: Some((nm, flag)), epilogue: ep, ..kernels::Linear::new(&xt, &wt, &y) }
                    .record(r)
                    .unwrap()
            }
            (None, Some(p)) => kernels::Linear {
                bias,
                epilogue: ep,
                kernel: Some(GemmKernel::Tiled(p)),
                ..kernels::Linear::new(&xt, &wt, &y)
            }
            .record(r)
            .unwrap(),
            (Some(nm), Some(p)) => kernels::Linear {
                bias,
                norm: Some((nm, flag)),
                epilogue: ep,
                kernel: Some(GemmKernel::Tiled(p)),
                ..kernels::Linear::new(&xt, &wt, &y)
            }
            .record(r)
            .unwrap(),
        }
    });
    let sc: Vec<f32> = (0..groups).flat_map(|g| md[g * 2 * k..g * 2 * k + k].to_vec()).collect();
    let sh: Vec<f32> = (0..groups).flat_map(|g| md[g * 2 * k + k..(g + 1) * 2 * k].to_vec()).collect();
    let xn = match pre {
        Pre::None => x.iter().map(|&v| v as f64).collect(),
        Pre::LayerAffine => reference::norm(&x, k, false, 1e-5, Some(&nw), Some(&nb), None),
        Pre::Rms => reference::norm(&x, k, true, 1e-5, Some(&nw), None, None),
        Pre::AdaLn(g) => reference::norm(&x, k, false, 1e-5, None, None, Some((&sc, &sh, g))),
        Pre::LayerPlain => reference::norm(&x, k, false, 1e-5, None, None, None),
    };
    let (want, mag) = want(&xn, &w, bias.then_some(&b[..]), (m, k, n), ep);
    // The f16-operand paths round x̂ and W to f16 (engine/tests/gemm_tiled.rs states the bound).
    let rel = if path.is_some_and(|p| p != GemmPath::Simt) { 2.5e-3 } else { 1e-5 };
    assert_close(&what, &e.read(&y).unwrap(), &want, |i| rel * mag[i] + 1e-5 * want[i].abs() + 1e-6);
    assert_eq!(e.read(&flags).unwrap(), vec![0.0, 0.0], "{what}: finite input raised the flag");
}

const SHAPES: [(usize, usize, usize); 6] =
    [(1, 7, 5), (5, 33, 17), (8, 100, 9), (9, 36, 300), (37, 129, 67), (41, 260, 70)];

#[test]
fn gemm_with_a_fused_norm_matches_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(21);
        let pres = [Pre::LayerAffine, Pre::Rms, Pre::AdaLn(1), Pre::LayerPlain, Pre::AdaLn(0)];
        for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
            for (pi, &pre) in pres.iter().enumerate() {
                // AdaLN with one modulation row per input row.
                let pre = if let Pre::AdaLn(0) = pre { Pre::AdaLn(m) } else { pre };
                let dtype = [DType::F32, DType::F16, DType::BF16][(si + pi) % 3];
                let act = Activation::ALL[(si + pi) % 5];
                let pad = if (si + pi) % 2 == 0 { 4 } else { 3 };
                check(e, &mut rng, (m, k, n), dtype, pad, pre, (si + pi) % 3 != 0, Epilogue::act(act));
            }
        }
    });
}

#[test]
fn tiled_gemm_with_a_fused_norm_matches_reference() {
    // The hardware GEMM's norm prologue (its SIMT path and the cooperative path's twin): rows on
    // both sides of its 128- and 64-row tiles, K past several 16-wide steps and ragged. Paths are
    // forced, so the hardware-kernels configuration would only repeat `features`.
    each_device(|e| {
        let mut rng = SplitMix64::new(24);
        let shapes = [(3, 37, 20), (70, 100, 65), (130, 33, 9)];
        let pres = [Pre::LayerAffine, Pre::Rms, Pre::AdaLn(1), Pre::LayerPlain];
        for (si, &shape) in shapes.iter().enumerate() {
            for (pi, &pre) in pres.iter().enumerate() {
                let path = [GemmPath::Simt, GemmPath::CoopTwin { cm: 16 }, GemmPath::CoopTwin { cm: 8 }][(si + pi) % 3];
                let dtype = [DType::F32, DType::BF16][(si + pi) % 2];
                let ep = if pi == 1 { Epilogue::SWIGLU } else { Epilogue::act(Activation::ALL[(si + pi) % 5]) };
                check_on(e, &mut rng, shape, dtype, 3, pre, pi % 2 == 0, ep, Some(path));
            }
        }
    });
}

#[test]
fn gated_gemm_matches_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(22);
        for (si, &shape) in SHAPES.iter().enumerate() {
            let dtype = [DType::F32, DType::F16, DType::BF16][si % 3];
            let act = [Activation::Silu, Activation::GeluTanh][si % 2];
            let ep = Epilogue { act, accumulate: false, glu: true };
            check(e, &mut rng, shape, dtype, 4, Pre::None, si % 2 == 1, ep);
            check(e, &mut rng, shape, dtype, 3, Pre::Rms, false, ep);
        }
    });
}

#[test]
fn a_fused_norm_flags_a_non_finite_row() {
    each(|e| {
        for m in [3, 20] {
            let (k, n) = (24, 8);
            let mut x = vec![1.0f32; m * k];
            x[(m - 1) * k + 5] = f32::NAN;
            let xt = e.upload("x", &[m, k], &x).unwrap();
            let wt = e.upload_weight("w", &[n, k], DType::F32, &vec![0.1; n * k]).unwrap();
            let y = e.zeros("y", &[m, n]).unwrap();
            let flags = e.zeros("flags", &[1, 3]).unwrap();
            let nm = Norm { kind: NormKind::Rms, eps: 1e-6, weight: None, bias: None, modulation: None };
            run(e, |r| {
                let flag = Some(FiniteFlag { flags: &flags, slot: 2 });
                kernels::Linear { norm: Some((&nm, flag)), ..kernels::Linear::new(&xt, &wt, &y) }.record(r).unwrap()
            });
            assert_eq!(e.read(&flags).unwrap(), vec![0.0, 0.0, 1.0], "M={m}: the NaN row did not raise slot 2 alone");
        }
    });
}

#[test]
fn head_norm_and_rope_match_reference() {
    // Qwen3's q_norm / k_norm then MRoPE on the q and k heads of a q | k | v row: 3 q heads and 2
    // k heads of 12, inside a wider buffer whose v columns must stay untouched.
    each(|e| {
        let mut rng = SplitMix64::new(23);
        let (s, qh, kh, d) = (7, 3, 2, 12);
        let cols = (qh + 2 * kh) * d;
        let x = rng.vec(s * cols, 3.0);
        let (wq, wk) = (rng.vec(d, 1.0), rng.vec(d, 1.0));
        let (cos, sin) = (rng.vec(s * d / 2, 1.0), rng.vec(s * d / 2, 1.0));
        let xt = e.upload("qkv", &[s, cols], &x).unwrap();
        let (wqt, wkt) = (e.upload("q_norm", &[d], &wq).unwrap(), e.upload("k_norm", &[d], &wk).unwrap());
        let (ct, st) = (e.upload("cos", &[s, d / 2], &cos).unwrap(), e.upload("sin", &[s, d / 2], &sin).unwrap());
        let qk = xt.slice_cols(0, (qh + kh) * d).unwrap();
        run(e, |r| {
            let norm = HeadNorm { q: &wqt, k: &wkt, q_heads: qh, eps: 1e-6 };
            kernels::rope_normed(r, &qk, qh + kh, d, &norm, &ct, &st).unwrap()
        });
        let got = e.read(&xt).unwrap();
        for row in 0..s {
            let mut normed = Vec::new();
            for h in 0..qh + kh {
                let head = &x[row * cols + h * d..row * cols + (h + 1) * d];
                let w = if h < qh { &wq } else { &wk };
                normed.extend(reference::norm(head, d, true, 1e-6, Some(w), None, None).iter().map(|&v| v as f32));
            }
            let want = reference::rope(
                &normed,
                1,
                qh + kh,
                d,
                &cos[row * d / 2..(row + 1) * d / 2],
                &sin[row * d / 2..(row + 1) * d / 2],
            );
            let what = format!("head norm + rope, row {row}");
            assert_allclose(&what, &got[row * cols..row * cols + (qh + kh) * d], &want, 1e-5, 1e-5);
            assert_eq!(
                &got[row * cols + (qh + kh) * d..(row + 1) * cols],
                &x[row * cols + (qh + kh) * d..(row + 1) * cols],
                "{what}: v changed"
            );
        }
    });
}

#[test]
fn attention_with_qk_norm_and_rope_matches_reference() {
    // The text model's attention (q_norm, k_norm, MRoPE, causal GQA) and the vision tower's (2-D
    // RoPE, one image per segment) on q | k | v columns, through both routes: the flash kernel
    // with the preparation fused, and the engine's choice (on a software adapter: one rope
    // dispatch in place, then attention.wgsl).
    each(|e| {
        let mut rng = SplitMix64::new(25);
        // (rows, q heads, kv heads, head_dim, q/k norm, segments)
        type Case = (usize, usize, usize, usize, bool, Option<Vec<usize>>);
        let cases: [Case; 3] =
            [(37, 4, 2, 16, true, None), (20, 2, 2, 64, false, Some(vec![12, 8])), (9, 2, 1, 128, true, None)];
        for (ci, (s, qh, kh, d, with_norm, segments)) in cases.into_iter().enumerate() {
            let cols = (qh + 2 * kh) * d;
            let x = rng.vec(s * cols, 2.0);
            let (wq, wk) = (rng.vec(d, 1.0), rng.vec(d, 1.0));
            let (cos, sin) = (rng.vec(s * d / 2, 1.0), rng.vec(s * d / 2, 1.0));
            let (wqt, wkt) = (e.upload("q_norm", &[d], &wq).unwrap(), e.upload("k_norm", &[d], &wk).unwrap());
            let (ct, st) = (e.upload("cos", &[s, d / 2], &cos).unwrap(), e.upload("sin", &[s, d / 2], &sin).unwrap());
            // Reference: each q and k head normed, then rotated, then attention.
            let mut qk = Vec::new();
            for row in 0..s {
                let mut normed = Vec::new();
                for h in 0..qh + kh {
                    let head = &x[row * cols + h * d..row * cols + (h + 1) * d];
                    let w = if h < qh { &wq } else { &wk };
                    let n: Vec<f64> = match with_norm {
                        true => reference::norm(head, d, true, 1e-6, Some(w), None, None),
                        false => head.iter().map(|&v| v as f64).collect(),
                    };
                    normed.extend(n.iter().map(|&v| v as f32));
                }
                let (c, sn) = (&cos[row * d / 2..(row + 1) * d / 2], &sin[row * d / 2..(row + 1) * d / 2]);
                qk.extend(reference::rope(&normed, 1, qh + kh, d, c, sn).iter().map(|&v| v as f32));
            }
            let take = |from: usize, heads: usize, src: &[f32], width: usize| -> Vec<f32> {
                (0..s).flat_map(|r| src[r * width + from * d..r * width + (from + heads) * d].to_vec()).collect()
            };
            let (q, k) = (take(0, qh, &qk, (qh + kh) * d), take(qh, kh, &qk, (qh + kh) * d));
            let v = take(qh + kh, kh, &x, cols);
            let ranges = segments.as_ref().map(|l| Mask::segments(l));
            let visible = |i: usize, j: usize| match &ranges {
                Some(r) => j >= r[i].0 && j < r[i].1,
                None => j <= i,
            };
            let want = reference::attention(&q, &k, &v, s, s, qh, kh, d, 1.0 / (d as f32).sqrt(), visible);
            // The engine's route and the flash kernel, unsplit and split: all in `features`, fewer
            // in the others (`runs_variant`).
            let variants = [None, Some(0), Some(2)];
            for (_, flash) in variants.into_iter().enumerate().filter(|&(v, _)| runs_variant(e, ci, v, variants.len()))
            {
                let xt = e.upload("qkv", &[s, cols], &x).unwrap();
                let o = e.zeros("o", &[s, qh * d]).unwrap();
                e.poison(&o).unwrap();
                let qkt = xt.slice_cols(0, (qh + kh) * d).unwrap();
                let norm = with_norm.then_some(HeadNorm { q: &wqt, k: &wkt, q_heads: qh, eps: 1e-6 });
                let spec = Attention {
                    heads: qh,
                    kv_heads: kh,
                    head_dim: d,
                    scale: 1.0 / (d as f32).sqrt(),
                    mask: Mask { causal: ranges.is_none().then_some(0), ranges: ranges.as_deref(), key_mask: None },
                    prep: Some(QkPrep { qk: &qkt, cos: &ct, sin: &st, norm }),
                    kernel: None,
                };
                let (qv, kv, vv) = (
                    xt.slice_cols(0, qh * d).unwrap(),
                    xt.slice_cols(qh * d, kh * d).unwrap(),
                    xt.slice_cols((qh + kh) * d, kh * d).unwrap(),
                );
                run(e, |r| {
                    let spec = Attention { kernel: flash.map(|split| AttentionKernel::Flash { split }), ..spec };
                    kernels::attention(r, &spec, &qv, &kv, &vv, &o).unwrap()
                });
                let what = format!("attention with prep s={s} h={qh}/{kh} d={d} norm={with_norm} flash={flash:?}");
                assert_allclose(&what, &e.read(&o).unwrap(), &want, 2e-5, 1e-4);
            }
        }
    });
}

#[test]
fn attention_with_projected_queries_matches_reference() {
    // The DiT's cross-attention: q = AdaLN(x)·W_qᵀ + b_q projected inside the attention (flash),
    // or by a GEMM first (the engine's route on a software adapter), over cached K/V with padded
    // keys; the norm's flag stays down on finite input.
    each(|e| {
        let mut rng = SplitMix64::new(26);
        let cases = [(41, 48, 3, 16, 33, DType::BF16), (5, 37, 2, 64, 20, DType::F32)];
        for (ci, (s, kin, heads, d, skv, dtype)) in cases.into_iter().enumerate() {
            let x = rng.vec(s * kin, 2.0);
            let md = rng.vec(2 * kin, 0.5);
            let w: Vec<f32> = rng.vec(heads * d * kin, 0.3).into_iter().map(|v| dtype.round(v)).collect();
            let b = rng.vec(heads * d, 0.5);
            let (k, v) = (rng.vec(skv * heads * d, 1.0), rng.vec(skv * heads * d, 1.0));
            let keep: Vec<u32> = (0..skv).map(|j| u32::from(j % 5 != 2)).collect();
            let xt = e.upload("x", &[s, kin], &x).unwrap();
            let mdt = e.upload("modulation", &[1, 2 * kin], &md).unwrap();
            let (scale, shift) = (mdt.slice_cols(0, kin).unwrap(), mdt.slice_cols(kin, kin).unwrap());
            let wt = e.upload_weight("to_q", &[heads * d, kin], dtype, &w).unwrap();
            let bt = e.upload("to_q.bias", &[heads * d], &b).unwrap();
            let (kt, vt) =
                (e.upload("k", &[skv, heads * d], &k).unwrap(), e.upload("v", &[skv, heads * d], &v).unwrap());
            let mask = e.upload_u32("keep", &keep).unwrap();
            let xn = reference::norm(&x, kin, false, 1e-5, None, None, Some((&md[..kin], &md[kin..], 1)));
            let q: Vec<f32> = (0..s * heads * d)
                .map(|i| {
                    let (r, c) = (i / (heads * d), i % (heads * d));
                    ((0..kin).map(|j| xn[r * kin + j] * w[c * kin + j] as f64).sum::<f64>() + b[c] as f64) as f32
                })
                .collect();
            let want =
                reference::attention(&q, &k, &v, s, skv, heads, heads, d, 1.0 / (d as f32).sqrt(), |_, j| keep[j] != 0);
            let variants = [None, Some(0), Some(4)];
            for (_, flash) in variants.into_iter().enumerate().filter(|&(v, _)| runs_variant(e, ci, v, variants.len()))
            {
                let qs = e.zeros("q", &[s, heads * d]).unwrap();
                let o = e.zeros("o", &[s, heads * d]).unwrap();
                e.poison(&o).unwrap();
                let flags = e.zeros("flags", &[1, 2]).unwrap();
                let norm = Norm {
                    kind: NormKind::Layer,
                    eps: 1e-5,
                    weight: None,
                    bias: None,
                    modulation: Some(Modulation { scale: &scale, shift: &shift }),
                };
                let proj = QProj {
                    x: &xt,
                    norm: Some(norm),
                    flag: Some(FiniteFlag { flags: &flags, slot: 1 }),
                    weight: &wt,
                    bias: &bt,
                    q: &qs,
                };
                let spec = Attention {
                    heads,
                    kv_heads: heads,
                    head_dim: d,
                    scale: 1.0 / (d as f32).sqrt(),
                    mask: Mask { key_mask: Some(&mask), ..Mask::default() },
                    prep: None,
                    kernel: None,
                };
                run(e, |r| {
                    let spec = Attention { kernel: flash.map(|split| AttentionKernel::Flash { split }), ..spec };
                    kernels::attention_projected(r, &spec, &proj, &kt, &vt, &o).unwrap()
                });
                let what =
                    format!("projected-q attention s={s} K={kin} h={heads} d={d} {} flash={flash:?}", dtype.name());
                assert_allclose(&what, &e.read(&o).unwrap(), &want, 2e-5, 1e-4);
                assert_eq!(e.read(&flags).unwrap(), vec![0.0, 0.0], "{what}: finite input raised the flag");
            }
        }
    });
}
