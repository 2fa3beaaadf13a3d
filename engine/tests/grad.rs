//! The backward pass's kernels against the f64 CPU references (`reference::*_grad`,
//! `Activation::derivative`), on random inputs of awkward shapes, outputs poisoned before each run
//! and strided views whose neighbouring columns must stay untouched, in every configuration:
//! LayerNorm's input gradient (plain, AdaLN-modulated per row group, with an affine weight; set
//! and accumulated), every activation's gradient, attention's (self-attention with dq, dk, dv
//! under segments, GQA and a causal mask; cross-attention's dq alone over a padded context), and
//! weights transposed bit for bit in every storage dtype (checked through the GEMM that uses
//! them: `x·W` computed as the forward GEMM on `Wᵀ`, bit-identical to the GEMM on the host's
//! transpose, and against the f64 product outside the cooperative configuration).
//!
//! Tolerances: norms and activations ≤ 1e-5 absolute + 1e-5 relative (f32 arithmetic on values of
//! order 1); attention ≤ 2e-5 + 1e-4 relative, as the forward attention; the GEMM's per-element
//! bound of the kernel tests (1e-5·Σ|x·w| + 1e-6).

mod common;

use common::{assert_allclose, assert_close, each};
use worldtokens_engine::kernels::{self, Activation, Attention, AttentionGrads, Mask, Modulation, Write};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::{reference, DType, Engine, Recorder};
use worldtokens_test_support::strided::Strided;

fn run(e: &Engine, f: impl FnOnce(&mut Recorder)) {
    let mut rec = e.recorder();
    f(&mut rec);
    rec.finish().expect("build graph").run().expect("run graph");
}

#[test]
fn layer_norm_grad_matches_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(21);
        // (rows, cols, modulation groups, affine, accumulate): one row, a width past the workgroup,
        // the DiT's shared modulation row, per-row modulation, an affine weight.
        for (rows, cols, groups, affine, acc) in
            [(1, 5, 0, false, false), (41, 77, 1, false, true), (9, 300, 9, true, false), (13, 48, 0, true, true)]
        {
            let x = rng.vec(rows * cols, 2.0);
            let dy = rng.vec(rows * cols, 1.0);
            let dx0 = rng.vec(rows * cols, 1.0);
            let w = rng.vec(cols, 1.0);
            let m = rng.vec(groups.max(1) * 2 * cols, 0.5);
            let xt = Strided::new(e, "x", rows, cols, 3, &x);
            let gt = Strided::new(e, "dy", rows, cols, 1, &dy);
            let dx = Strided::new(e, "dx", rows, cols, 2, &dx0);
            let wt = e.upload("w", &[cols], &w).unwrap();
            let mt = e.upload("modulation", &[groups.max(1), 2 * cols], &m).unwrap();
            let (scale, shift) = (mt.slice_cols(0, cols).unwrap(), mt.slice_cols(cols, cols).unwrap());
            let modulation = (groups > 0).then_some(Modulation { scale: &scale, shift: &shift });
            if !acc {
                e.poison(&dx).unwrap();
            }
            let write = if acc { Write::Accumulate } else { Write::Set };
            run(e, |r| {
                kernels::layer_norm_grad(r, &xt, &gt, 1e-5, affine.then_some(&wt), modulation, &dx, write).unwrap()
            });
            // The reference's scale is one row per input row.
            let per_row: Option<Vec<f32>> = (groups > 0).then(|| {
                (0..rows)
                    .flat_map(|r| {
                        let g = if groups == 1 { 0 } else { r / (rows / groups) };
                        m[g * 2 * cols..g * 2 * cols + cols].to_vec()
                    })
                    .collect()
            });
            let mut want = vec![0.0; rows * cols];
            for r in 0..rows {
                let row = |v: &[f32]| v[r * cols..(r + 1) * cols].to_vec();
                let sc = per_row.as_ref().map(|s| row(s));
                let g = reference::layer_norm_grad(
                    &row(&x),
                    &row(&dy),
                    cols,
                    1e-5,
                    affine.then_some(&w[..]),
                    sc.as_deref(),
                );
                want[r * cols..(r + 1) * cols].copy_from_slice(&g);
            }
            if acc {
                want.iter_mut().zip(&dx0).for_each(|(w, d)| *w += *d as f64);
            }
            let what = format!("layer norm grad {rows}×{cols} groups={groups} affine={affine} accumulate={acc}");
            assert_allclose(&what, &e.read(&dx).unwrap(), &want, 1e-5, 1e-5);
            dx.assert_padding_untouched(e, &what);
        }
    });
}

#[test]
fn activation_grads_match_reference() {
    each(|e| {
        let mut rng = SplitMix64::new(22);
        let (rows, cols) = (7, 131);
        // Inputs across each activation's range, and exact zeros (ReLU's kink).
        let mut x = rng.vec(rows * cols, 4.0);
        x[..5].fill(0.0);
        let dy = rng.vec(rows * cols, 1.0);
        let xt = Strided::new(e, "x", rows, cols, 1, &x);
        let gt = Strided::new(e, "dy", rows, cols, 2, &dy);
        for act in Activation::ALL {
            let y = Strided::new(e, "dx", rows, cols, 1, &vec![0.0; rows * cols]);
            e.poison(&y).unwrap();
            run(e, |r| kernels::activation_grad(r, act, &xt, &gt, &y).unwrap());
            let want: Vec<f64> = x.iter().zip(&dy).map(|(&a, &g)| g as f64 * act.derivative(a as f64)).collect();
            let what = format!("activation grad {act:?}");
            assert_allclose(&what, &e.read(&y).unwrap(), &want, 1e-5, 1e-5);
            y.assert_padding_untouched(e, &what);
        }
    });
}

struct Case {
    sq: usize,
    skv: usize,
    heads: usize,
    kv_heads: usize,
    d: usize,
    causal: bool,
    segments: Option<Vec<usize>>,
    key_pad: bool,
    /// Keys and values are constants: dq only.
    cross: bool,
}

#[test]
fn attention_grad_matches_reference() {
    let c = |sq, skv, heads, kv_heads, d, causal, segments: Option<Vec<usize>>, key_pad, cross| Case {
        sq,
        skv,
        heads,
        kv_heads,
        d,
        causal,
        segments,
        key_pad,
        cross,
    };
    let cases = [
        c(1, 1, 1, 1, 4, false, None, false, false),
        c(41, 41, 4, 4, 12, false, None, false, false), // the DiT's self-attention, head_dim 12
        c(82, 82, 2, 2, 16, false, Some(vec![41, 41]), false, false), // a batch of two sequences
        c(70, 70, 4, 2, 32, true, None, false, false),  // causal GQA, past one workgroup
        c(41, 12, 4, 4, 12, false, None, false, true),  // cross-attention to world tokens
        c(9, 39, 2, 2, 16, false, None, true, true),    // cross to a padded prompt
        c(5, 67, 1, 1, 100, false, None, true, false),  // head_dim not a multiple of 8
    ];
    each(|e| {
        let mut rng = SplitMix64::new(23);
        for a in &cases {
            let (hd, kd) = (a.heads * a.d, a.kv_heads * a.d);
            let q = rng.vec(a.sq * hd, 1.0);
            let k = rng.vec(a.skv * kd, 1.0);
            let v = rng.vec(a.skv * kd, 1.0);
            let dout = rng.vec(a.sq * hd, 1.0);
            let qt = Strided::new(e, "q", a.sq, hd, 3, &q);
            let kt = Strided::new(e, "k", a.skv, kd, 1, &k);
            let vt = Strided::new(e, "v", a.skv, kd, 2, &v);
            let gt = Strided::new(e, "dout", a.sq, hd, 1, &dout);
            let dq = Strided::new(e, "dq", a.sq, hd, 1, &vec![0.0; a.sq * hd]);
            let dk = Strided::new(e, "dk", a.skv, kd, 2, &vec![0.0; a.skv * kd]);
            let dv = Strided::new(e, "dv", a.skv, kd, 1, &vec![0.0; a.skv * kd]);
            for t in [&dq, &dk, &dv] {
                e.poison(t).unwrap();
            }
            let stats = e.zeros("stats", &[a.sq, 3 * a.heads]).unwrap();
            let ranges = a.segments.as_ref().map(|s| Mask::segments(s));
            let keep: Vec<u32> =
                (0..a.skv).map(|j| u32::from(!(a.key_pad && (j % 5 == 2 || j + 3 >= a.skv)))).collect();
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
            let grads = AttentionGrads { dq: &dq, dkv: (!a.cross).then_some((&dk.view, &dv.view)) };
            run(e, |r| kernels::attention_grad(r, &spec, &qt, &kt, &vt, &gt, &stats, grads).unwrap());
            let visible = |i: usize, j: usize| {
                let seg_ok = ranges.as_ref().is_none_or(|r| j >= r[i].0 && j < r[i].1);
                seg_ok && (!a.causal || j <= i) && keep[j] != 0
            };
            let (wq, wk, wv) = reference::attention_grad(
                &q, &k, &v, &dout, a.sq, a.skv, a.heads, a.kv_heads, a.d, spec.scale, visible,
            );
            let what = format!(
                "attention grad sq={} skv={} h={}/{} d={} causal={} seg={:?} pad={} cross={}",
                a.sq, a.skv, a.heads, a.kv_heads, a.d, a.causal, a.segments, a.key_pad, a.cross
            );
            assert_allclose(&format!("{what}: dq"), &e.read(&dq).unwrap(), &wq, 2e-5, 1e-4);
            dq.assert_padding_untouched(e, &what);
            if !a.cross {
                assert_allclose(&format!("{what}: dk"), &e.read(&dk).unwrap(), &wk, 2e-5, 1e-4);
                assert_allclose(&format!("{what}: dv"), &e.read(&dv).unwrap(), &wv, 2e-5, 1e-4);
                dk.assert_padding_untouched(e, &what);
                dv.assert_padding_untouched(e, &what);
            }
        }
    });
}

#[test]
fn transposed_weights_multiply_as_the_original() {
    each(|e| {
        let mut rng = SplitMix64::new(24);
        // (rows, cols) of W, the rows of x, and whether W is a column view of a wider weight:
        // odd sizes, sizes off the 8-element row padding, a view.
        for (n, k, m, view) in [(5, 3, 4, false), (17, 40, 9, false), (33, 7, 41, true), (64, 129, 3, true)] {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let extra = if view { 3 } else { 0 };
                let full: Vec<f32> = rng.vec(n * (k + extra), 0.5).into_iter().map(|v| dtype.round(v)).collect();
                let wide = e.upload_weight("w", &[n, k + extra], dtype, &full).unwrap();
                let w = if view { wide.slice_cols(extra, k).unwrap() } else { wide.clone() };
                let wv: Vec<f32> =
                    (0..n).flat_map(|r| full[r * (k + extra) + extra..(r + 1) * (k + extra)].to_vec()).collect();
                let wt = kernels::transposed_weight(e, "wT", &w).unwrap();
                assert_eq!(wt.shape(), [k, n]);
                // y = x·W (x: m × n), the GEMM y = x·(Wᵀ)ᵀ on the transposed weight.
                let x = rng.vec(m * n, 1.0);
                let xt = Strided::new(e, "x", m, n, 1, &x);
                let y = Strided::new(e, "y", m, k, 2, &vec![0.0; m * k]);
                e.poison(&y).unwrap();
                run(e, |r| kernels::Linear::new(&xt, &wt, &y).record(r).unwrap());
                let want: Vec<f64> = (0..m * k)
                    .map(|i| (0..n).map(|j| x[(i / k) * n + j] as f64 * wv[j * k + i % k] as f64).sum())
                    .collect();
                let mag: Vec<f64> = (0..m * k)
                    .map(|i| (0..n).map(|j| (x[(i / k) * n + j] * wv[j * k + i % k]).abs() as f64).sum())
                    .collect();
                let what = format!("x·W through Wᵀ, W {n}×{k} {} view={view}", dtype.name());
                // Bit for bit: the same GEMM on Wᵀ transposed on the host and uploaded gives the
                // same output, in every configuration (whatever operand precision its path has).
                let host: Vec<f32> = (0..k * n).map(|i| wv[(i % n) * k + i / n]).collect();
                let ht = e.upload_weight("wT host", &[k, n], dtype, &host).unwrap();
                let yh = e.zeros("y host", &[m, k]).unwrap();
                run(e, |r| kernels::Linear::new(&xt, &ht, &yh).record(r).unwrap());
                let (got, host_got) = (e.read(&y).unwrap(), e.read(&yh).unwrap());
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&host_got), "{what}: against the host's transpose");
                // And against the f64 product, except where the cooperative path's f16 operands
                // round it (its own bounds: engine/tests/gemm_tiled.rs).
                if common::config_name(e) != "cooperative" {
                    assert_close(&what, &got, &want, |i| 1e-5 * mag[i] + 1e-6);
                }
                y.assert_padding_untouched(e, &what);
            }
        }
    });
}
