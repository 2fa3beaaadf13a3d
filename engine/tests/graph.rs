//! Recorded graphs: built once, replayed many times with identical results, one submit per run,
//! and nothing created on replay.

mod common;

use common::{assert_allclose, each, each_private, Setup};
use worldtokens_engine::kernels::{self, Activation, Attention, Epilogue, Mask};
use worldtokens_engine::rng::SplitMix64;
use worldtokens_engine::{reference, DType, ParamsBinding};

/// Unmasked self-attention of the q | k | v columns of `qkv` into `out` (`heads` of width / heads).
fn self_attention(
    rec: &mut worldtokens_engine::Recorder,
    qkv: &worldtokens_engine::Tensor,
    heads: usize,
    out: &worldtokens_engine::Tensor,
) {
    let d = qkv.cols() / 3;
    let hd = d / heads;
    let spec = Attention {
        heads,
        kv_heads: heads,
        head_dim: hd,
        scale: 1.0 / (hd as f32).sqrt(),
        mask: Mask::default(),
        prep: None,
        kernel: None,
    };
    let (q, k, v) = (qkv.slice_cols(0, d).unwrap(), qkv.slice_cols(d, d).unwrap(), qkv.slice_cols(2 * d, d).unwrap());
    kernels::attention(rec, &spec, &q, &k, &v, out).unwrap();
}

#[test]
fn replay_is_identical_and_creates_nothing() {
    each_private(|e| {
        let mut rng = SplitMix64::new(11);
        let (s, d, heads, f) = (19, 48, 3, 72);
        let hd = d / heads;
        let x0 = rng.vec(s * d, 1.0);
        let wqkv = rng.vec(3 * d * d, 0.2);
        let wo = rng.vec(d * d, 0.2);
        let w1 = rng.vec(f * d, 0.2);
        let b1 = rng.vec(f, 0.1);
        let w2 = rng.vec(d * f, 0.2);

        let x = e.upload("x", &[s, d], &x0).unwrap();
        let h = e.zeros("h", &[s, d]).unwrap();
        let qkv = e.zeros("qkv", &[s, 3 * d]).unwrap();
        let att = e.zeros("att", &[s, d]).unwrap();
        let mid = e.zeros("mid", &[s, f]).unwrap();
        let wqkv_t = e.upload_weight("wqkv", &[3 * d, d], DType::F32, &wqkv).unwrap();
        let wo_t = e.upload_weight("wo", &[d, d], DType::F32, &wo).unwrap();
        let w1_t = e.upload_weight("w1", &[f, d], DType::F32, &w1).unwrap();
        let b1_t = e.upload("b1", &[f], &b1).unwrap();
        let w2_t = e.upload_weight("w2", &[d, f], DType::F32, &w2).unwrap();

        let mut rec = e.recorder();
        rec.region("attention");
        kernels::layer_norm(&mut rec, &x, None, None, 1e-5, &h).unwrap();
        kernels::Linear::new(&h, &wqkv_t, &qkv).record(&mut rec).unwrap();
        self_attention(&mut rec, &qkv, heads, &att);
        kernels::Linear { epilogue: Epilogue::RESIDUAL, ..kernels::Linear::new(&att, &wo_t, &x) }
            .record(&mut rec)
            .unwrap();
        rec.region("mlp");
        kernels::layer_norm(&mut rec, &x, None, None, 1e-5, &h).unwrap();
        kernels::Linear {
            bias: Some(&b1_t),
            epilogue: Epilogue::act(Activation::GeluErf),
            ..kernels::Linear::new(&h, &w1_t, &mid)
        }
        .record(&mut rec)
        .unwrap();
        kernels::Linear { epilogue: Epilogue::RESIDUAL, ..kernels::Linear::new(&mid, &w2_t, &x) }
            .record(&mut rec)
            .unwrap();
        let out = rec.output(&x).unwrap();
        let graph = rec.finish().unwrap();
        assert_eq!(graph.len(), 7);

        // CPU reference of the same block.
        let cpu = |x0: &[f32]| -> Vec<f64> {
            let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
            let h = f32s(reference::norm(x0, d, false, 1e-5, None, None, None));
            let qkv = f32s(reference::linear(&h, &wqkv, None, s, d, 3 * d, Activation::None));
            let cols =
                |c0: usize| (0..s).flat_map(|r| qkv[r * 3 * d + c0..r * 3 * d + c0 + d].to_vec()).collect::<Vec<f32>>();
            let att = f32s(reference::attention(
                &cols(0),
                &cols(d),
                &cols(2 * d),
                s,
                s,
                heads,
                heads,
                hd,
                1.0 / (hd as f32).sqrt(),
                |_, _| true,
            ));
            let proj = reference::linear(&att, &wo, None, s, d, d, Activation::None);
            let x1: Vec<f32> = x0.iter().zip(&proj).map(|(a, b)| (*a as f64 + b) as f32).collect();
            let h = f32s(reference::norm(&x1, d, false, 1e-5, None, None, None));
            let mid = f32s(reference::linear(&h, &w1, Some(&b1), s, d, f, Activation::GeluErf));
            let y = reference::linear(&mid, &w2, None, s, f, d, Activation::None);
            x1.iter().zip(&y).map(|(a, b)| *a as f64 + b).collect()
        };

        let before = e.counters();
        let mut first: Option<Vec<f32>> = None;
        for run in 0..4 {
            e.write(&x, &x0).unwrap(); // the graph updates x in place: reset the input each step
            let report = graph.run().unwrap();
            let got = report.outputs[out].clone();
            match &first {
                None => {
                    assert_allclose("block output", &got, &cpu(&x0), 1e-4, 1e-4);
                    first = Some(got);
                }
                Some(f) => assert_eq!(&got, f, "replay {run} differs from the first run"),
            }
            if e.caps.timestamps {
                let names: Vec<&str> = report.gpu_ms.iter().map(|(n, _)| n.as_str()).collect();
                assert_eq!(names, ["attention", "mlp"]);
                assert!(report.gpu_ms.iter().all(|(_, ms)| ms.is_finite() && *ms >= 0.0));
            } else {
                assert!(report.gpu_ms.is_empty());
            }
        }
        assert_eq!(e.counters(), before, "replaying the graph created GPU objects");

        // New input, same graph: the result follows the input.
        let x1 = rng.vec(s * d, 1.0);
        e.write(&x, &x1).unwrap();
        let got = graph.run().unwrap().outputs[out].clone();
        assert_allclose("block output, second input", &got, &cpu(&x1), 1e-4, 1e-4);
        assert_eq!(e.counters(), before);
    });
}

#[test]
fn pipelines_are_cached_across_graphs() {
    each_private(|e| {
        let x = e.upload("x", &[5, 16], &[0.5; 80]).unwrap();
        let w = e.upload_weight("w", &[9, 16], DType::BF16, &[0.25; 144]).unwrap();
        let y = e.zeros("y", &[5, 9]).unwrap();
        let build = || {
            let mut rec = e.recorder();
            kernels::Linear::new(&x, &w, &y).record(&mut rec).unwrap();
            rec.finish().unwrap()
        };
        let before = e.counters();
        let g1 = build();
        let after_first = e.counters();
        // Where the parameters are inlined (the features configuration on llvmpipe), the
        // register GEMM's block really was: a failed inlining quietly binds it instead.
        if e.params == ParamsBinding::Inline {
            assert!(after_first.inlined > before.inlined, "the GEMM's parameters were not inlined");
        } else {
            assert_eq!(after_first.inlined, before.inlined, "inlined under {:?}", e.params);
        }
        assert_eq!(after_first.inline_refused, before.inline_refused, "a parameter block could not be inlined");
        let g2 = build();
        let after_second = e.counters();
        assert_eq!(after_first.pipelines, after_second.pipelines, "the second graph recompiled a pipeline");
        assert_eq!(after_first.shader_modules, after_second.shader_modules);
        assert_eq!(after_second.bind_groups, after_first.bind_groups + 1);
        g1.run().unwrap();
        g2.run().unwrap();
        assert_eq!(e.read(&y).unwrap(), vec![0.5 * 0.25 * 16.0; 45]);
    });
}

#[test]
fn repeated_dispatches_share_bind_groups_and_parameters() {
    each_private(|e| {
        let a = e.upload("a", &[3, 5], &[1.0; 15]).unwrap();
        let y = e.zeros("y", &[3, 5]).unwrap();
        let before = e.counters();
        let mut rec = e.recorder();
        for _ in 0..10 {
            kernels::axpy(&mut rec, 0.5, &a, &y).unwrap();
        }
        kernels::axpy(&mut rec, 0.25, &a, &y).unwrap(); // other parameters: a second bind group
        let g = rec.finish().unwrap();
        assert_eq!(e.counters().bind_groups - before.bind_groups, 2);
        g.run().unwrap();
        assert_eq!(e.read(&y).unwrap(), vec![5.25; 15], "each repeat must still run");
    });
}

/// A tensor larger than one storage binding is refused when recorded, by name; a window of it that
/// fits is bound at an offset. Where even the buffer limit is below one binding's worth plus a row,
/// such a tensor cannot exist, and creating it must be refused by name instead.
#[test]
fn oversized_binding_names_the_tensor() {
    const NAME: &str = "model.language_model.embed_tokens.weight";
    each(|e| {
        let limit = e.limits().max_storage_buffer_binding_size as usize; // bytes
        let cols = 1024;
        let rows = limit / (4 * cols) + 1; // one f32 row more than one binding holds
        if (rows * cols * 4) as u64 > e.limits().max_buffer_size {
            let err = e.zeros(NAME, &[rows, cols]).unwrap_err().to_string();
            assert!(err.contains(NAME) && err.contains("max_buffer_size"), "{err}");
            return;
        }
        let big = e.zeros(NAME, &[rows, cols]).unwrap();
        // A gather reads the whole table but writes only 3 rows: one big allocation, not two.
        let ids = e.upload_u32("ids", &[0, 1, 2]).unwrap();
        let out = e.zeros("rows", &[3, cols]).unwrap();
        let err = kernels::gather_rows(&mut e.recorder(), &big, &ids, &out).unwrap_err().to_string();
        assert!(err.contains(NAME) && err.contains("max_storage_buffer_binding_size"), "{err}");
        // A window of the same buffer that fits is fine: rows at the end are bound at an offset.
        let tail = big.slice_rows(rows - 3, 3).unwrap();
        e.write(&tail, &(0..3 * cols).map(|v| v as f32).collect::<Vec<_>>()).unwrap();
        e.poison(&out).unwrap();
        let mut rec = e.recorder();
        kernels::gather_rows(&mut rec, &tail, &ids, &out).unwrap();
        rec.finish().unwrap().run().unwrap();
        assert_eq!(e.read(&out).unwrap(), (0..3 * cols).map(|v| v as f32).collect::<Vec<_>>());
    });
}

/// The uniform binding hardware adapters get (`ParamsBinding::Uniform`), on this adapter too: a
/// graph of norm, GEMMs (bias, activation, residual) and attention gives the storage binding's
/// results, replay after replay. (Not a whole test configuration: llvmpipe compiles anew at every
/// dispatch whose uniform values changed.)
#[test]
fn uniform_parameters_give_the_storage_results() {
    let run = |binding: ParamsBinding| -> Vec<Vec<f32>> {
        let opts = worldtokens_engine::DeviceOptions { params: Some(binding), ..Setup::Features.options() };
        let e = worldtokens_engine::Engine::new(&opts).unwrap();
        assert_eq!(e.params, binding);
        let mut rng = SplitMix64::new(29);
        let (s, d, heads, f) = (13, 40, 5, 56);
        let x = e.upload("x", &[s, d], &rng.vec(s * d, 1.0)).unwrap();
        let h = e.zeros("h", &[s, d]).unwrap();
        let qkv = e.zeros("qkv", &[s, 3 * d]).unwrap();
        let att = e.zeros("att", &[s, d]).unwrap();
        let mid = e.zeros("mid", &[s, f]).unwrap();
        let wqkv = e.upload_weight("wqkv", &[3 * d, d], DType::BF16, &rng.vec(3 * d * d, 0.2)).unwrap();
        let w1 = e.upload_weight("w1", &[f, d], DType::F32, &rng.vec(f * d, 0.2)).unwrap();
        let b1 = e.upload("b1", &[f], &rng.vec(f, 0.1)).unwrap();
        let w2 = e.upload_weight("w2", &[d, f], DType::F32, &rng.vec(d * f, 0.2)).unwrap();
        let mut rec = e.recorder();
        kernels::layer_norm(&mut rec, &x, None, None, 1e-5, &h).unwrap();
        kernels::Linear::new(&h, &wqkv, &qkv).record(&mut rec).unwrap();
        self_attention(&mut rec, &qkv, heads, &att);
        kernels::Linear {
            bias: Some(&b1),
            epilogue: Epilogue::act(Activation::GeluErf),
            ..kernels::Linear::new(&att, &w1, &mid)
        }
        .record(&mut rec)
        .unwrap();
        kernels::Linear { epilogue: Epilogue::RESIDUAL, ..kernels::Linear::new(&mid, &w2, &x) }
            .record(&mut rec)
            .unwrap();
        let graph = rec.finish().unwrap();
        (0..2)
            .map(|_| {
                graph.run().unwrap();
                e.read(&x).unwrap()
            })
            .collect()
    };
    let (uniform, storage) = (run(ParamsBinding::Uniform), run(ParamsBinding::Storage));
    // The residual accumulates into x, so the second replay differs from the first in both.
    assert_ne!(storage[0], storage[1]);
    for (i, (u, s)) in uniform.iter().zip(&storage).enumerate() {
        assert_allclose(&format!("replay {i}, uniform vs storage"), u, s, 1e-6, 1e-6);
    }
}
