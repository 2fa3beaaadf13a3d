//! Quantized weights beyond one plain matrix (kernels.rs and gemm_tiled.rs test every path on
//! those): stacked layers in an arena written part by part, row views into it (the scale offset of
//! a view), batched GEMMs over it (the scale offset of each batch), a fused norm and a gated unit,
//! on the register kernel and every tiled path, against the f64 reference with outputs poisoned;
//! and the refusals: malformed integers or scales named by tensor, and the kernels that do not
//! read quantized weights.
//!
//! Tolerance: the f32 paths' GEMM bound, 1e-5·Σ|x·w| + 1e-5·|y| + 1e-6; the f16-operand paths
//! 3.5e-3·Σ|x·w| + 1e-6 (gemm_tiled.rs derives the bounds; x is rounded to f16 there).

mod common;

use common::{assert_close, each, each_device};
use worldtokens_engine::kernels::{self, Batch, Epilogue, GemmPath, Norm, NormKind};
use worldtokens_engine::quant::quantize;
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::tuning::GemmKernel;
use worldtokens_engine::{reference, DType, Engine, Tensor, WeightRows};

fn kernels_of(e: &Engine) -> Vec<GemmKernel> {
    std::iter::once(GemmKernel::Register).chain(GemmPath::all_for(&e.caps).into_iter().map(GemmKernel::Tiled)).collect()
}

fn bound(kernel: GemmKernel, x: &[f32], w: &[f32], (m, k, n): (usize, usize, usize)) -> Vec<f64> {
    let rel = if kernel.half() { 3.5e-3 } else { 1e-5 };
    (0..m * n)
        .map(|i| {
            let (r, c) = (i / n, i % n);
            rel * (0..k).map(|j| (x[r * k + j] * w[c * k + j]).abs() as f64).sum::<f64>() + 1e-6
        })
        .collect()
}

/// `blocks` layers of (n, k) stacked in one arena, part by part; a view of block 1's rows and a
/// batched GEMM over all blocks, each against the reference.
fn stacked(e: &Engine, rng: &mut SplitMix64, dtype: DType, (m, k, n): (usize, usize, usize)) {
    let blocks = 3;
    let arena = e.weight_arena("stack", &[blocks * n, k], dtype).unwrap();
    let mut host = Vec::new();
    for b in 0..blocks {
        let raw = rng.vec(n * k, 0.5);
        let q = quantize(dtype, &raw, n, k, "part").unwrap();
        e.write_weight_rows(&arena, b * n, WeightRows::Quantized { data: &q.data, scales: &q.scales }).unwrap();
        host.push(q.dequantize());
    }
    let x = rng.vec(blocks * m * k, 1.0);
    let xt = e.upload("x", &[blocks * m, k], &x).unwrap();
    for kernel in kernels_of(e) {
        let what = format!("{kernel:?} {} M={m} K={k} N={n}", dtype.name());
        // Block 1 alone, through a view that starts at its rows.
        let view = arena.slice_rows(n, n).unwrap();
        let x0 = xt.slice_rows(0, m).unwrap();
        let y = e.zeros("y", &[m, n]).unwrap();
        e.poison(&y).unwrap();
        let mut rec = e.recorder();
        kernels::Linear { kernel: Some(kernel), ..kernels::Linear::new(&x0, &view, &y) }.record(&mut rec).unwrap();
        rec.finish().unwrap().run().unwrap();
        let want = reference::linear(&x[..m * k], &host[1], None, m, k, n, kernels::Activation::None);
        let b = bound(kernel, &x[..m * k], &host[1], (m, k, n));
        assert_close(&format!("{what} view of block 1"), &e.read(&y).unwrap(), &want, |i| b[i]);
        // Every block in one batched dispatch, each its own x rows and weights.
        let yb = e.zeros("yb", &[blocks * m, n]).unwrap();
        e.poison(&yb).unwrap();
        let w0 = arena.slice_rows(0, n).unwrap();
        let y0 = yb.slice_rows(0, m).unwrap();
        let batch = Batch { count: blocks, x: m * k, w_rows: n, y: m * n, bias: 0, norm: 0 };
        let mut rec = e.recorder();
        kernels::Linear { kernel: Some(kernel), batch: Some(batch), ..kernels::Linear::new(&x0, &w0, &y0) }
            .record(&mut rec)
            .unwrap();
        rec.finish().unwrap().run().unwrap();
        let got = e.read(&yb).unwrap();
        for (bi, w) in host.iter().enumerate() {
            let xs = &x[bi * m * k..(bi + 1) * m * k];
            let want = reference::linear(xs, w, None, m, k, n, kernels::Activation::None);
            let b = bound(kernel, xs, w, (m, k, n));
            assert_close(&format!("{what} batch {bi}"), &got[bi * m * n..(bi + 1) * m * n], &want, |i| b[i]);
        }
    }
}

#[test]
fn stacked_views_and_batches_read_their_own_scales() {
    each_device(|e| {
        let mut rng = SplitMix64::new(41);
        stacked(e, &mut rng, DType::Int8, (5, 72, 20));
        stacked(e, &mut rng, DType::Int4 { group: 32 }, (70, 96, 12));
        stacked(e, &mut rng, DType::Int4 { group: 128 }, (9, 256, 36));
    });
}

#[test]
fn a_fused_norm_and_a_gated_unit_on_quantized_weights() {
    each_device(|e| {
        let mut rng = SplitMix64::new(42);
        for (dtype, (m, k, n)) in [(DType::Int8, (7, 100, 19)), (DType::Int4 { group: 64 }, (40, 128, 33))] {
            let x = rng.vec(m * k, 1.0);
            let nw = rng.vec(k, 1.0);
            let raw = rng.vec(2 * n * k, 0.5);
            let w = worldtokens_engine::quant::read_back(dtype, &raw, 2 * n, k).unwrap();
            let (xt, nwt) = (e.upload("x", &[m, k], &x).unwrap(), e.upload("nw", &[k], &nw).unwrap());
            let wt = e.upload_weight("w", &[2 * n, k], dtype, &raw).unwrap();
            let norm = Norm { kind: NormKind::Rms, eps: 1e-6, weight: Some(&nwt), bias: None, modulation: None };
            // The RMSNorm'd rows, then silu(gate)·up.
            let xn: Vec<f32> = x
                .chunks(k)
                .flat_map(|r| {
                    let inv = 1.0 / ((r.iter().map(|v| (v * v) as f64).sum::<f64>() / k as f64 + 1e-6).sqrt());
                    r.iter().zip(&nw).map(move |(v, g)| (*v as f64 * inv) as f32 * g).collect::<Vec<_>>()
                })
                .collect();
            let g = reference::linear(&xn, &w[..n * k], None, m, k, n, kernels::Activation::Silu);
            let u = reference::linear(&xn, &w[n * k..], None, m, k, n, kernels::Activation::None);
            let want: Vec<f64> = g.iter().zip(&u).map(|(a, b)| a * b).collect();
            for kernel in kernels_of(e) {
                let y = e.zeros("y", &[m, n]).unwrap();
                e.poison(&y).unwrap();
                let mut rec = e.recorder();
                kernels::Linear {
                    norm: Some((&norm, None)),
                    epilogue: Epilogue::SWIGLU,
                    kernel: Some(kernel),
                    ..kernels::Linear::new(&xt, &wt, &y)
                }
                .record(&mut rec)
                .unwrap();
                rec.finish().unwrap().run().unwrap();
                // Each half's error bound carried through the product (as gemm_tiled.rs does).
                let (bg, bu) = (bound(kernel, &xn, &w[..n * k], (m, k, n)), bound(kernel, &xn, &w[n * k..], (m, k, n)));
                let what = format!("{kernel:?} {} normed SwiGLU", dtype.name());
                assert_close(&what, &e.read(&y).unwrap(), &want, |i| {
                    1.13 * bg[i] * u[i].abs() + g[i].abs() * bu[i] + 1.13 * bg[i] * bu[i] + 1e-5 * want[i].abs()
                });
            }
        }
    });
}

fn err(r: worldtokens_engine::Result<Tensor>) -> String {
    r.map(|_| ()).unwrap_err().to_string()
}

#[test]
fn malformed_quantized_weights_are_refused_by_name() {
    each(|e| {
        let q = quantize(DType::Int4 { group: 32 }, &[0.25; 4 * 64], 4, 64, "w").unwrap();
        let g32 = DType::Int4 { group: 32 };
        assert!(e.upload_quantized("ok", &[4, 64], g32, &q.data, &q.scales).is_ok());
        let nan = [1.0, f32::NAN, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let m = err(e.upload_quantized("blk.w", &[4, 64], g32, &q.data, &nan));
        assert!(m.contains("blk.w") && m.contains("scale 1"), "{m}");
        let m = err(e.upload_quantized("blk.w", &[4, 64], g32, &q.data[..100], &q.scales));
        assert!(m.contains("blk.w") && m.contains("100 bytes"), "{m}");
        let m = err(e.upload_quantized("blk.w", &[4, 32], g32, &q.data, &q.scales));
        assert!(m.contains("blk.w") && m.contains("expected 64"), "{m}");
        let m = err(e.upload_weight("blk.w", &[2, 48], DType::Int4 { group: 32 }, &[0.5; 96]));
        assert!(m.contains("blk.w") && m.contains("do not divide"), "{m}");
        let m = err(e.upload_weight_bytes("blk.w", &[2, 8], DType::Int8, &[0; 16]));
        assert!(m.contains("scales"), "{m}");
        // Columns of a quantized matrix, a quantized gather table, a quantized backward pass.
        let t = e.upload_weight("t", &[3, 32], DType::Int8, &[0.5; 96]).unwrap();
        assert!(t.slice_cols(0, 8).is_err());
        let (idx, y) = (e.upload_u32("i", &[0]).unwrap(), e.zeros("y", &[1, 32]).unwrap());
        let m = kernels::gather_rows(&mut e.recorder(), &t, &idx, &y).unwrap_err().to_string();
        assert!(m.contains("int8"), "{m}");
        let m = err(kernels::transposed_weight(e, "tt", &t));
        assert!(m.contains("--keep"), "{m}");
    });
}
