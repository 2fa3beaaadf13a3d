//! Every kernel against the f64 CPU reference on fresh random inputs of awkward shapes, with outputs
//! poisoned (NaN) before each run, in both configurations (optional features on and forced off).
//!
//! Tolerances: GEMM |err| ≤ 1e-5·Σ|x·w| + 1e-6 per element (f32 accumulation; the reference uses the
//! weights as stored, so f16/bf16 weights get the same bound); norms, RoPE, element-wise ≤ 1e-5
//! absolute + 1e-5 relative; attention ≤ 2e-5 + 1e-4 relative; sinusoids ≤ 2e-6 absolute.

mod common;

use common::{assert_allclose, assert_close, each, engine, runs_variant, Setup};
use worldtokens_engine::kernels::{self, Activation, Attention, Epilogue, Mask, Modulation, Norm, NormKind, Sinusoid};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::tuning::AttentionKernel;
use worldtokens_engine::{quant, reference, DType, Engine, Recorder, Tensor};
use worldtokens_test_support::strided::Strided;

fn run(e: &Engine, f: impl FnOnce(&mut Recorder)) {
    let mut rec = e.recorder();
    f(&mut rec);
    rec.finish().expect("build graph").run().expect("run graph");
}

fn strided(e: &Engine, name: &str, rows: usize, cols: usize, pad: usize, data: &[f32]) -> Strided {
    Strided::new(e, name, rows, cols, pad, data)
}

/// (with bias, epilogue) pairs the GEMM tests cycle through.
fn epilogue(i: usize) -> (bool, Epilogue) {
    let all = [
        (false, Epilogue::NONE),
        (true, Epilogue::act(Activation::GeluTanh)),
        (true, Epilogue::act(Activation::GeluErf)),
        (false, Epilogue::act(Activation::Silu)),
        (true, Epilogue::act(Activation::Relu)),
        (true, Epilogue::RESIDUAL),
    ];
    all[i % all.len()]
}

/// One GEMM against the reference, x a view with `x_pad` columns each side (y with one), the
/// padding checked afterwards. `xvec`: whether x must qualify for the vec4 read path (XVEC: the
/// bound view's offset and stride multiples of 4) or must not.
#[allow(clippy::too_many_arguments)]
fn check_linear(
    e: &Engine,
    rng: &mut SplitMix64,
    (m, k, n): (usize, usize, usize),
    dtype: DType,
    x_pad: usize,
    xvec: bool,
    (with_bias, ep): (bool, Epilogue),
) {
    let x = rng.vec(m * k, 1.0);
    let raw = rng.vec(n * k, 0.5);
    // The weights as the kernel reads them: rounded, or quantized (on upload) and dequantized.
    let w = quant::read_back(dtype, &raw, n, k).unwrap();
    let b = rng.vec(n, 0.5);
    let y0 = rng.vec(m * n, 1.0);
    let xt = strided(e, "x", m, k, x_pad, &x);
    let wt = e.upload_weight("w", &[n, k], dtype, &raw).unwrap();
    let bt = e.upload("b", &[n], &b).unwrap();
    let yt = strided(e, "y", m, n, 1, &y0);
    if !ep.accumulate {
        e.poison(&yt).unwrap();
    }
    let what = format!("linear M={m} K={k} N={n} {} bias={with_bias} {ep:?} x_pad={x_pad}", dtype.name());
    run(e, |r| {
        let v = r.view(&xt).unwrap();
        assert_eq!(v.off % 4 == 0 && v.stride % 4 == 0, xvec, "{what}: not the intended x read path");
        kernels::Linear { bias: with_bias.then_some(&bt), epilogue: ep, ..kernels::Linear::new(&xt, &wt, &yt) }
            .record(r)
            .unwrap()
    });
    let got = e.read(&yt).unwrap();
    let mut want = reference::linear(&x, &w, with_bias.then_some(&b[..]), m, k, n, ep.act);
    if ep.accumulate {
        want.iter_mut().zip(&y0).for_each(|(w, y)| *w += *y as f64);
    }
    let mag: Vec<f64> = (0..m * n)
        .map(|i| {
            let (r, c) = (i / n, i % n);
            (0..k).map(|j| (x[r * k + j] * w[c * k + j]).abs() as f64).sum::<f64>()
        })
        .collect();
    assert_close(&what, &got, &want, |i| 1e-5 * mag[i] + 1e-5 * want[i].abs() + 1e-6);
    yt.assert_padding_untouched(e, &what);
}

#[test]
fn linear_matches_reference() {
    // (M, K, N): single row, GEMV, tile remainders, K not a multiple of 8, large K. Pad 4 keeps x
    // vec4-aligned when K is a multiple of 4 (XVEC path), pad 3 never is.
    let shapes = [(1, 7, 5), (3, 33, 17), (8, 64, 9), (9, 100, 300), (37, 129, 67), (70, 1030, 261), (20, 4100, 12)];
    each(|e| {
        let mut rng = SplitMix64::new(1);
        for (si, &(m, k, n)) in shapes.iter().enumerate() {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let ep = epilogue(si + dtype.wdt().unwrap() as usize);
                let pad = if si % 2 == 0 { 4 } else { 3 };
                check_linear(e, &mut rng, (m, k, n), dtype, pad, pad == 4 && k % 4 == 0, ep);
            }
        }
    });
}

#[test]
fn linear_vec4_path_matches_reference() {
    // The XVEC path (x read as vec4) on shapes around its tiles: K a multiple of 4 but not of 8
    // (a ragged 8-chunk), N below, at and past one workgroup's 256 columns, M below and past the
    // row block (and the split-K path for M ≤ 8), large K.
    let shapes = [(9, 4, 3), (16, 12, 256), (17, 36, 257), (33, 260, 70), (64, 1028, 9), (5, 516, 33), (2, 8, 600)];
    each(|e| {
        let mut rng = SplitMix64::new(12);
        for (si, &shape) in shapes.iter().enumerate() {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let ep = epilogue(si + 2 * dtype.wdt().unwrap() as usize);
                check_linear(e, &mut rng, shape, dtype, 4, true, ep);
            }
        }
    });
}

#[test]
fn quantized_linear_matches_reference() {
    // The register kernel (its split-K path for M ≤ 8 and its row-block path) on int8 and int4
    // weights: int8 with K not a multiple of 8, int4 with K a multiple of its group but not of
    // 128 where the group allows; N not a multiple of 4. Its vec4 and scalar x reads alternate.
    let int4 = |g| DType::Int4 { group: g };
    let cases = [
        ((1, 7, 5), DType::Int8),
        ((3, 96, 17), int4(32)),
        ((9, 1030, 67), DType::Int8),
        ((37, 192, 261), int4(64)),
        ((8, 384, 9), int4(128)),
        ((20, 160, 30), int4(32)),
        ((70, 64, 13), int4(64)),
        ((5, 4100, 12), DType::Int8),
    ];
    each(|e| {
        let mut rng = SplitMix64::new(13);
        for (si, &(shape, dtype)) in cases.iter().enumerate() {
            let pad = if si % 2 == 0 { 4 } else { 3 };
            let xvec = pad == 4 && shape.1 % 4 == 0;
            check_linear(e, &mut rng, shape, dtype, pad, xvec, epilogue(si));
        }
    });
}

#[test]
fn norms_match_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(2);
        for &(rows, cols) in &[(1, 1), (3, 7), (5, 100), (2, 1000), (4, 2051)] {
            let x: Vec<f32> = rng.vec(rows * cols, 2.0).into_iter().map(|v| v + 3.0).collect();
            let w = rng.vec(cols, 1.0);
            let b = rng.vec(cols, 1.0);
            let xt = strided(e, "x", rows, cols, 2, &x);
            let (wt, bt) = (e.upload("w", &[cols], &w).unwrap(), e.upload("b", &[cols], &b).unwrap());
            let cases: [(NormKind, bool, bool, f32); 4] = [
                (NormKind::Layer, true, true, 1e-6),
                (NormKind::Layer, false, false, 1e-5),
                (NormKind::Rms, true, false, 1e-6),
                (NormKind::Rms, false, false, 1e-5),
            ];
            for (kind, affine, bias, eps) in cases {
                let y = strided(e, "y", rows, cols, 1, &vec![0.0; rows * cols]);
                e.poison(&y).unwrap();
                let n = Norm { kind, eps, weight: affine.then_some(&wt), bias: bias.then_some(&bt), modulation: None };
                run(e, |r| kernels::norm(r, &n, &xt, &y).unwrap());
                let want = reference::norm(
                    &x,
                    cols,
                    kind == NormKind::Rms,
                    eps,
                    affine.then_some(&w[..]),
                    bias.then_some(&b[..]),
                    None,
                );
                let what = format!("{kind:?} ({rows}, {cols}) affine={affine} bias={bias}");
                assert_allclose(&what, &e.read(&y).unwrap(), &want, 1e-5, 1e-5);
                y.assert_padding_untouched(e, &what);
            }
        }
    });
}

#[test]
fn per_head_rms_norm() {
    // q_norm / k_norm: (S, H·D) viewed as (S·H, D), one weight of D shared by all heads.
    each(|e| {
        let mut rng = SplitMix64::new(3);
        let (s, h, d) = (5, 3, 24);
        let x = rng.vec(s * h * d, 3.0);
        let w = rng.vec(d, 1.0);
        let xt = e.upload("q", &[s, h * d], &x).unwrap();
        // The output is rows 1..=s of a poisoned (s + 2)-row buffer: the rows around it must stay.
        let around = e.zeros("q normed", &[s + 2, h * d]).unwrap();
        e.poison(&around).unwrap();
        let yt = around.slice_rows(1, s).unwrap();
        let wt = e.upload("q_norm", &[d], &w).unwrap();
        run(e, |r| {
            kernels::rms_norm(r, &xt.reshape(&[s * h, d]).unwrap(), Some(&wt), 1e-6, &yt.reshape(&[s * h, d]).unwrap())
                .unwrap()
        });
        let want = reference::norm(&x, d, true, 1e-6, Some(&w), None, None);
        assert_allclose("per-head RMSNorm", &e.read(&yt).unwrap(), &want, 1e-5, 1e-5);
        let all = e.read(&around).unwrap();
        let outside = all[..h * d].iter().chain(&all[(s + 1) * h * d..]);
        assert!(
            outside.into_iter().all(|v| v.to_bits() == f32::NAN.to_bits()),
            "per-head RMSNorm wrote outside its rows"
        );
    });
}

#[test]
fn adaln_modulation() {
    each(|e| {
        let mut rng = SplitMix64::new(4);
        let (rows, cols) = (41, 77);
        let x = rng.vec(rows * cols, 2.0);
        let xt = e.upload("x", &[rows, cols], &x).unwrap();
        for groups in [1, 41] {
            // One projection output per group: [scale | shift] (the DiT's norm1.linear order).
            let m = rng.vec(groups * 2 * cols, 1.0);
            let mt = e.upload("emb", &[groups, 2 * cols], &m).unwrap();
            let (scale, shift) = (mt.slice_cols(0, cols).unwrap(), mt.slice_cols(cols, cols).unwrap());
            let y = strided(e, "y", rows, cols, 2, &vec![0.0; rows * cols]);
            e.poison(&y).unwrap();
            let n = Norm {
                kind: NormKind::Layer,
                eps: 1e-5,
                weight: None,
                bias: None,
                modulation: Some(Modulation { scale: &scale, shift: &shift }),
            };
            run(e, |r| kernels::norm(r, &n, &xt, &y).unwrap());
            let sc: Vec<f32> = (0..groups).flat_map(|g| m[g * 2 * cols..g * 2 * cols + cols].to_vec()).collect();
            let sh: Vec<f32> = (0..groups).flat_map(|g| m[g * 2 * cols + cols..(g + 1) * 2 * cols].to_vec()).collect();
            let want = reference::norm(&x, cols, false, 1e-5, None, None, Some((&sc, &sh, groups)));
            let what = format!("AdaLN groups={groups}");
            assert_allclose(&what, &e.read(&y).unwrap(), &want, 1e-5, 1e-5);
            y.assert_padding_untouched(e, &what);
        }
    });
}

#[test]
fn rope_matches_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(5);
        for &(rows, heads, d) in &[(1, 1, 2), (5, 3, 10), (17, 4, 64), (9, 2, 128)] {
            let half = d / 2;
            // Applied to the k columns of a fused [q | k | v] projection, as in the vision tower.
            let qkv = rng.vec(rows * 3 * heads * d, 1.0);
            let qkvt = e.upload("qkv", &[rows, 3 * heads * d], &qkv).unwrap();
            let angles = rng.vec(rows * half, 20.0);
            let cos: Vec<f32> = angles.iter().map(|a| a.cos()).collect();
            let sin: Vec<f32> = angles.iter().map(|a| a.sin()).collect();
            let (ct, st) =
                (e.upload("cos", &[rows, half], &cos).unwrap(), e.upload("sin", &[rows, half], &sin).unwrap());
            let k = qkvt.slice_cols(heads * d, heads * d).unwrap();
            run(e, |r| kernels::rope(r, &k, heads, d, &ct, &st).unwrap());
            let k_in: Vec<f32> = (0..rows)
                .flat_map(|r| qkv[r * 3 * heads * d + heads * d..r * 3 * heads * d + 2 * heads * d].to_vec())
                .collect();
            let want = reference::rope(&k_in, rows, heads, d, &cos, &sin);
            assert_allclose(&format!("rope ({rows}, {heads}×{d})"), &e.read(&k).unwrap(), &want, 1e-5, 1e-5);
            // q and v columns untouched.
            let whole = e.read(&qkvt).unwrap();
            for r in 0..rows {
                let row = r * 3 * heads * d;
                assert_eq!(whole[row..row + heads * d], qkv[row..row + heads * d], "q columns changed");
                assert_eq!(
                    whole[row + 2 * heads * d..row + 3 * heads * d],
                    qkv[row + 2 * heads * d..row + 3 * heads * d],
                    "v changed"
                );
            }
        }
    });
}

struct AttnCase {
    sq: usize,
    skv: usize,
    heads: usize,
    kv_heads: usize,
    d: usize,
    causal: bool,
    segments: Option<Vec<usize>>,
    key_pad: bool,
}

#[test]
fn attention_matches_reference() {
    let c = |sq, skv, heads, kv_heads, d, causal, segments: Option<Vec<usize>>, key_pad| AttnCase {
        sq,
        skv,
        heads,
        kv_heads,
        d,
        causal,
        segments,
        key_pad,
    };
    let cases = vec![
        c(1, 1, 1, 1, 8, false, None, false),
        c(1, 600, 1, 1, 64, false, None, false),  // many key tiles
        c(130, 130, 2, 2, 32, true, None, false), // causal across query blocks
        c(150, 150, 2, 1, 16, false, Some(vec![70, 3, 77]), false), // segments straddling query blocks
        c(7, 7, 2, 1, 16, true, None, false),     // causal GQA
        c(70, 70, 4, 2, 128, true, None, false),  // text model: GQA 2:1, head_dim 128, > one chunk
        c(50, 50, 3, 3, 64, false, Some(vec![20, 30]), false), // vision: two images, bidirectional per image
        c(9, 130, 2, 2, 256, false, None, true),  // cross-attention over a padded context, head_dim 256
        c(41, 33, 12, 12, 64, false, None, false), // DiT cross-attention shape class
        c(5, 67, 1, 1, 100, false, None, true),   // head_dim not a multiple of the workgroup
    ];
    each(|e| {
        let mut rng = SplitMix64::new(6);
        // Both kernels: the engine's choice for this adapter, and the flash kernel, unsplit and
        // with its keys split 2 and 8 ways (8 leaves some runs without keys in most cases); every
        // variant in `features`, one variant per case in `unchecked shaders`, and the engine's
        // choice and one flash variant per case in the others (`runs_variant`).
        for (ci, a) in cases.iter().enumerate() {
            let (hd, kd) = (a.heads * a.d, a.kv_heads * a.d);
            let q = rng.vec(a.sq * hd, 1.0);
            let k = rng.vec(a.skv * kd, 1.0);
            let v = rng.vec(a.skv * kd, 1.0);
            let qt = strided(e, "q", a.sq, hd, 5, &q);
            let kt = strided(e, "k", a.skv, kd, 3, &k);
            let vt = strided(e, "v", a.skv, kd, 1, &v);
            let ot = strided(e, "o", a.sq, hd, 2, &vec![0.0; a.sq * hd]);
            e.poison(&ot).unwrap();
            let seg_of = |i: usize| -> (usize, usize) {
                let mut lo = 0;
                for &len in a.segments.as_ref().unwrap() {
                    if i < lo + len {
                        return (lo, lo + len);
                    }
                    lo += len;
                }
                (lo, lo)
            };
            let ranges = a.segments.as_ref().map(|s| Mask::segments(s));
            let keep: Vec<u32> =
                (0..a.skv).map(|j| if a.key_pad && (j % 7 == 3 || j >= a.skv - 4) { 0 } else { 1 }).collect();
            let mask = a.key_pad.then(|| e.upload_u32("key mask", &keep).unwrap());
            let spec = Attention {
                heads: a.heads,
                kv_heads: a.kv_heads,
                head_dim: a.d,
                scale: 1.0 / (a.d as f32).sqrt(),
                mask: Mask { causal: a.causal.then_some(0), ranges: ranges.as_deref(), key_mask: mask.as_ref() },
                prep: None,
                kernel: None,
            };
            let want = reference::attention(&q, &k, &v, a.sq, a.skv, a.heads, a.kv_heads, a.d, spec.scale, |i, j| {
                let seg_ok = a.segments.is_none() || {
                    let (lo, hi) = seg_of(i);
                    j >= lo && j < hi
                };
                seg_ok && (!a.causal || j <= i) && keep[j] != 0
            });
            let variants = [None, Some(0), Some(2), Some(8)];
            for (_, flash) in variants.into_iter().enumerate().filter(|&(v, _)| runs_variant(e, ci, v, variants.len()))
            {
                e.poison(&ot).unwrap();
                run(e, |r| {
                    let spec = Attention { kernel: flash.map(|split| AttentionKernel::Flash { split }), ..spec };
                    kernels::attention(r, &spec, &qt, &kt, &vt, &ot).unwrap()
                });
                let what = format!(
                    "attention sq={} skv={} h={}/{} d={} causal={} seg={:?} pad={} flash={flash:?}",
                    a.sq, a.skv, a.heads, a.kv_heads, a.d, a.causal, a.segments, a.key_pad
                );
                assert_allclose(&what, &e.read(&ot).unwrap(), &want, 2e-5, 1e-4);
                ot.assert_padding_untouched(e, &what);
            }
        }
    });
}

/// On llvmpipe the launcher refuses a shape whose loops would pass the driver's silent iteration
/// limit (docs/DESIGN.md); on any other adapter the same shape must be accepted (the limit is
/// llvmpipe's own), so the test checks something on every adapter.
#[test]
fn attention_refuses_what_llvmpipe_would_cut_short() {
    let e = engine(Setup::Features);
    let (q, k) = (e.zeros("q", &[1, 256]).unwrap(), e.zeros("k", &[1200, 256]).unwrap());
    let o = e.zeros("o", &[1, 256]).unwrap();
    let spec =
        Attention { heads: 1, kv_heads: 1, head_dim: 256, scale: 1.0, mask: Mask::default(), prep: None, kernel: None };
    let r = kernels::attention(&mut e.recorder(), &spec, &q, &k, &k, &o);
    if e.gpu.info.driver.contains("llvmpipe") {
        let err = r.unwrap_err().to_string();
        assert!(err.contains("llvmpipe") && err.contains("1200 keys"), "{err}");
    } else {
        r.unwrap_or_else(|e| panic!("refused off llvmpipe: {e}"));
    }
}

/// The shaders' f16 and bf16 unpacking (shaders/weights.wgsl) against the `half` crate on every
/// 16-bit pattern: zeros, subnormals, the extreme exponents, ±inf and NaN. Through the gather
/// (one element at a time) and, for every finite pattern, through the tiled GEMM's 8-element reads
/// (x = the identity, so y = Wᵀ exactly).
#[test]
fn half_and_bfloat_decode_every_bit_pattern() {
    let cols = 128;
    each(|e| {
        for dtype in [DType::F16, DType::BF16] {
            let decode = |b: u16| match dtype {
                DType::F16 => half::f16::from_bits(b).to_f32(),
                _ => half::bf16::from_bits(b).to_f32(),
            };
            let all: Vec<u16> = (0..=u16::MAX).collect();
            let bytes: Vec<u8> = all.iter().flat_map(|b| b.to_le_bytes()).collect();
            let rows = all.len() / cols;
            let table = e.upload_weight_bytes("every pattern", &[rows, cols], dtype, &bytes).unwrap();
            let ids = e.upload_u32("ids", &(0..rows as u32).collect::<Vec<_>>()).unwrap();
            let y = e.zeros("decoded", &[rows, cols]).unwrap();
            e.poison(&y).unwrap();
            run(e, |r| kernels::gather_rows(r, &table, &ids, &y).unwrap());
            let want: Vec<f32> = all.iter().map(|&b| decode(b)).collect();
            let got = e.read(&y).unwrap();
            assert_allclose(&format!("{} decode (gather)", dtype.name()), &got, &want, 0.0, 0.0);
            // Signed zeros keep their sign (the comparison above cannot see it).
            for b in [0x0000u16, 0x8000] {
                assert_eq!(got[b as usize].to_bits(), want[b as usize].to_bits(), "{} {b:#06x}", dtype.name());
            }

            let finite: Vec<u16> = all.iter().copied().filter(|&b| decode(b).is_finite()).collect();
            let n = finite.len() / cols;
            let bytes: Vec<u8> = finite[..n * cols].iter().flat_map(|b| b.to_le_bytes()).collect();
            let w = e.upload_weight_bytes("finite patterns", &[n, cols], dtype, &bytes).unwrap();
            let eye: Vec<f32> = (0..cols * cols).map(|i| f32::from(i / cols == i % cols)).collect();
            let x = e.upload("identity", &[cols, cols], &eye).unwrap();
            let yt = e.zeros("Wᵀ", &[cols, n]).unwrap();
            e.poison(&yt).unwrap();
            run(e, |r| kernels::Linear::new(&x, &w, &yt).record(r).unwrap());
            let want: Vec<f32> = (0..cols * n).map(|i| decode(finite[(i % n) * cols + i / n])).collect();
            assert_allclose(&format!("{} decode (GEMM)", dtype.name()), &e.read(&yt).unwrap(), &want, 0.0, 0.0);
        }
    });
}

#[test]
fn attention_row_without_keys_is_zero() {
    each(|e| {
        let (q, k) = (e.upload("q", &[2, 8], &[1.0; 16]).unwrap(), e.upload("k", &[3, 8], &[1.0; 24]).unwrap());
        let o = e.zeros("o", &[2, 8]).unwrap();
        e.poison(&o).unwrap();
        let mask = e.upload_u32("mask", &[0, 0, 0]).unwrap();
        let spec = Attention {
            heads: 1,
            kv_heads: 1,
            head_dim: 8,
            scale: 1.0,
            mask: Mask { key_mask: Some(&mask), ..Default::default() },
            prep: None,
            kernel: None,
        };
        run(e, |r| kernels::attention(r, &spec, &q, &k, &k, &o).unwrap());
        assert_eq!(e.read(&o).unwrap(), vec![0.0; 16]);
    });
}

#[test]
fn elementwise_ops_match_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(7);
        for &(rows, cols) in &[(1, 1), (3, 65), (70, 33)] {
            let n = rows * cols;
            let (a, b, y0) = (rng.vec(n, 3.0), rng.vec(n, 3.0), rng.vec(n, 1.0));
            let at = strided(e, "a", rows, cols, 2, &a);
            let bt = strided(e, "b", rows, cols, 1, &b);
            type Op = fn(&mut Recorder, &Tensor, &Tensor, &Tensor) -> worldtokens_engine::Result<()>;
            let silu = |x: f64| x / (1.0 + (-x).exp());
            type Reference<'r> = Box<dyn Fn(usize) -> f64 + 'r>;
            let ops: Vec<(&str, Op, Reference)> = vec![
                ("copy", |r, a, _, y| kernels::copy(r, a, y), Box::new(|i| a[i] as f64)),
                ("add", |r, a, b, y| kernels::add(r, a, b, y), Box::new(|i| a[i] as f64 + b[i] as f64)),
                ("mul", |r, a, b, y| kernels::mul(r, a, b, y), Box::new(|i| a[i] as f64 * b[i] as f64)),
                ("axpy", |r, a, _, y| kernels::axpy(r, 0.25, a, y), Box::new(|i| y0[i] as f64 + 0.25 * a[i] as f64)),
                (
                    "euler",
                    |r, a, _, y| kernels::euler_step(r, 0.125, a, y),
                    Box::new(|i| y0[i] as f64 + 0.125 * a[i] as f64),
                ),
                ("scale", |r, a, _, y| kernels::scale(r, -1.5, a, y), Box::new(|i| -1.5 * a[i] as f64)),
                ("swiglu", |r, a, b, y| kernels::swiglu(r, a, b, y), Box::new(|i| silu(a[i] as f64) * b[i] as f64)),
                (
                    "gelu_erf",
                    |r, a, _, y| kernels::activation(r, Activation::GeluErf, a, y),
                    Box::new(|i| Activation::GeluErf.apply(a[i] as f64)),
                ),
                (
                    "gelu_tanh",
                    |r, a, _, y| kernels::activation(r, Activation::GeluTanh, a, y),
                    Box::new(|i| Activation::GeluTanh.apply(a[i] as f64)),
                ),
                (
                    "relu",
                    |r, a, _, y| kernels::activation(r, Activation::Relu, a, y),
                    Box::new(|i| a[i].max(0.0) as f64),
                ),
            ];
            for (name, op, want_fn) in ops {
                let yt = strided(e, "y", rows, cols, 3, &y0);
                if name != "axpy" && name != "euler" {
                    e.poison(&yt).unwrap();
                }
                run(e, |r| op(r, &at, &bt, &yt).unwrap());
                let want: Vec<f64> = (0..n).map(&want_fn).collect();
                let what = format!("{name} ({rows}, {cols})");
                assert_allclose(&what, &e.read(&yt).unwrap(), &want, 1e-5, 1e-5);
                yt.assert_padding_untouched(e, &what);
            }
        }
    });
}

#[test]
fn gather_and_scatter_rows() {
    each(|e| {
        let mut rng = SplitMix64::new(8);
        let (rows, cols) = (13, 37);
        for dtype in [DType::F32, DType::F16, DType::BF16] {
            let table: Vec<f32> = rng.vec(rows * cols, 2.0).into_iter().map(|v| dtype.round(v)).collect();
            let tt = e.upload_weight("embed", &[rows, cols], dtype, &table).unwrap();
            let idx = [12u32, 0, 5, 5, 99, 7];
            let it = e.upload_u32("ids", &idx).unwrap();
            let y0 = rng.vec(idx.len() * cols, 1.0);
            let yt = strided(e, "rows", idx.len(), cols, 3, &y0);
            run(e, |r| kernels::gather_rows(r, &tt, &it, &yt).unwrap());
            let want: Vec<f64> = idx
                .iter()
                .enumerate()
                .flat_map(|(i, &j)| (0..cols).map(move |c| (i, j as usize, c)))
                .map(|(i, j, c)| if j < rows { table[j * cols + c] as f64 } else { y0[i * cols + c] as f64 })
                .collect();
            let what = format!("gather {}", dtype.name());
            assert_allclose(&what, &e.read(&yt).unwrap(), &want, 0.0, 0.0);
            yt.assert_padding_untouched(e, &what);
        }
        // Scatter into prompt slots, then accumulate (DeepStack) into the same slots.
        let (s, n) = (20, 6);
        let slots = [3u32, 4, 5, 10, 11, 25];
        let base = rng.vec(s * cols, 1.0);
        let src = rng.vec(n * cols, 1.0);
        let add = rng.vec(n * cols, 1.0);
        let (yt, st, at, it) = (
            e.upload("hidden", &[s, cols], &base).unwrap(),
            strided(e, "image embeds", n, cols, 1, &src),
            e.upload("deepstack", &[n, cols], &add).unwrap(),
            e.upload_u32("slots", &slots).unwrap(),
        );
        run(e, |r| {
            kernels::scatter_rows(r, &st, &it, &yt, false).unwrap();
            kernels::scatter_rows(r, &at, &it, &yt, true).unwrap();
        });
        let mut want: Vec<f64> = base.iter().map(|&v| v as f64).collect();
        for (i, &j) in slots.iter().enumerate() {
            if (j as usize) < s {
                for c in 0..cols {
                    want[j as usize * cols + c] = src[i * cols + c] as f64 + add[i * cols + c] as f64;
                }
            }
        }
        assert_allclose("scatter + accumulate", &e.read(&yt).unwrap(), &want, 1e-6, 1e-6);
    });
}

#[test]
fn sinusoidal_features() {
    each(|e| {
        let t = [0.0f32, 250.0, 500.0, 750.0, 999.0];
        let tt = e.upload("buckets", &[t.len()], &t).unwrap();
        // diffusers Timesteps(256, flip_sin_to_cos, shift 1) and the GR00T action encoder (width 768).
        for s in [
            Sinusoid { half: 128, denom: 127.0, base: 10000.0, cos_first: true },
            Sinusoid { half: 384, denom: 384.0, base: 10000.0, cos_first: false },
            Sinusoid { half: 3, denom: 3.0, base: 10000.0, cos_first: false },
        ] {
            let y = strided(e, "features", t.len(), 2 * s.half, 4, &vec![0.0; t.len() * 2 * s.half]);
            e.poison(&y).unwrap();
            run(e, |r| kernels::sinusoidal(r, &s, &tt, &y).unwrap());
            let freq = s.frequencies();
            // The table against the formula in f64: the f32 exponent (as PyTorch forms it) carries
            // about |exponent|·ε of relative error into exp.
            for (j, &fj) in freq.iter().enumerate() {
                let exponent = -(s.base as f64).ln() * j as f64 / s.denom as f64;
                let bound = (exponent.abs() + 1.0) * 2.0 * f32::EPSILON as f64 * exponent.exp();
                assert!((fj as f64 - exponent.exp()).abs() <= bound, "freq[{j}] = {fj} vs {}", exponent.exp());
            }
            let want = reference::sinusoid(&t, &freq, s.cos_first);
            assert_allclose(&format!("{s:?}"), &e.read(&y).unwrap(), &want, 2e-6, 0.0);
            y.assert_padding_untouched(e, &format!("{s:?}"));
        }
    });
}

#[test]
fn patch_merge_is_a_view() {
    // Rows arrive in merge-block order (docs/REFERENCE.md §3.5), so the 2×2 merge (N, C) → (N/4, 4C)
    // is a reshape of the same buffer: row i of the merged view is rows 4i..4i+4 back to back.
    each(|e| {
        let (n, c) = (12, 5);
        let x: Vec<f32> = (0..n * c).map(|v| v as f32).collect();
        let t = e.upload("patches", &[n, c], &x).unwrap();
        let merged = t.reshape(&[n / 4, 4 * c]).unwrap();
        let y = e.zeros("merged", &[n / 4, 4 * c]).unwrap();
        run(e, |r| kernels::copy(r, &merged, &y).unwrap());
        assert_eq!(e.read(&y).unwrap(), x);
        assert!(t.slice_cols(0, 3).unwrap().reshape(&[3, 12]).is_err(), "a strided view must not reshape");
    });
}

#[test]
fn shape_errors_name_the_tensors() {
    let e = engine(Setup::Features);
    let x = e.zeros("activations", &[4, 16]).unwrap();
    let w = e.upload_weight("blocks.0.fc1.weight", &[8, 12], DType::BF16, &[0.0; 96]).unwrap();
    let y = e.zeros("out", &[4, 8]).unwrap();
    let mut rec = e.recorder();
    let err = kernels::Linear::new(&x, &w, &y).record(&mut rec).unwrap_err().to_string();
    assert!(err.contains("activations") && err.contains("blocks.0.fc1.weight") && err.contains("[8, 12]"), "{err}");
    let err = e.upload_weight("w", &[3, 3], DType::F32, &[0.0; 8]).unwrap_err().to_string();
    assert!(err.contains("8 values for shape [3, 3]"), "{err}");
}
