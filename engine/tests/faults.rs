//! Device faults (issue 13): after the device is lost every call returns an error that says so,
//! nothing aborts, and a fresh engine works; a tensor larger than the adapter's buffer limit is
//! refused before anything is allocated, with a message naming the limit.

use worldtokens_engine::{DType, Engine, Error};
use worldtokens_test_support::engines::{engine, Setup};

/// A private engine on the tests' adapter (this test destroys its device).
fn fresh() -> Engine {
    Engine::new(&Setup::Features.options()).expect("GPU tests need an adapter")
}

#[test]
fn a_lost_device_fails_every_call_with_a_clear_error_and_a_new_engine_works() {
    let e = fresh();
    let t = e.upload("a", &[4], &[1.0, 2.0, 3.0, 4.0]).unwrap();
    let mut rec = e.recorder();
    let y = e.zeros("y", &[4]).unwrap();
    worldtokens_engine::kernels::add(&mut rec, &t, &t, &y).unwrap();
    let out = rec.output(&y).unwrap();
    let graph = rec.finish().unwrap();
    assert_eq!(graph.run().unwrap().outputs[out], [2.0, 4.0, 6.0, 8.0]);

    e.gpu.device.destroy();
    let lost = |r: Result<(), Error>, what: &str| match r {
        Err(Error::DeviceLost(m)) => assert!(!m.is_empty(), "{what}"),
        other => panic!("{what} after the device was destroyed: {other:?}"),
    };
    lost(graph.run().map(|_| ()), "Graph::run");
    lost(e.read(&t).map(|_| ()), "Engine::read");
    lost(e.write(&t, &[0.0; 4]), "Engine::write");
    lost(e.upload("b", &[4], &[0.0; 4]).map(|_| ()), "Engine::upload");
    lost(e.upload_weight("w", &[8, 8], DType::BF16, &[0.0; 64]).map(|_| ()), "Engine::upload_weight");
    lost(e.finish_uploads(), "Engine::finish_uploads");
    lost(e.recorder().finish().map(|_| ()), "Recorder::finish");
    lost(e.check_device(), "Engine::check_device");
    let msg = e.read(&t).unwrap_err().to_string();
    assert!(msg.contains("device was lost") && msg.contains("create a new one"), "{msg}");
    // Still errors, again and again; and a new engine on the same adapter works.
    lost(graph.run().map(|_| ()), "Graph::run again");
    drop((graph, t, y, e));
    let again = fresh();
    let t = again.upload("a", &[3], &[1.0, 2.0, 3.0]).unwrap();
    assert_eq!(again.read(&t).unwrap(), [1.0, 2.0, 3.0]);
}

#[test]
fn tensors_beyond_the_buffer_limit_are_refused_before_allocating() {
    let e = engine(Setup::Features);
    let max = e.limits().max_buffer_size;
    // Rows × padded columns × 2 bytes just over the limit: refused by the size alone.
    let cols = 4096usize;
    let rows = (max / (cols as u64 * 2) + 1) as usize;
    let err = e.check_fits("huge.weight", &[rows, cols], DType::BF16, None).unwrap_err().to_string();
    assert!(err.contains("huge.weight") && err.contains("max_buffer_size") && err.contains(&max.to_string()), "{err}");
    assert!(e.check_fits("fine.weight", &[1024, cols], DType::BF16, None).is_ok());
    // Overflowing shapes saturate instead of wrapping to a small size.
    assert!(e.check_fits("wrap", &[usize::MAX, usize::MAX], DType::F32, None).is_err());
    assert!(e.zeros("wrap", &[1 << 40, 1 << 40]).is_err());
}

/// Mappings of this process (Linux): a driver that compiles code at run time adds executable ones.
fn mappings() -> Option<usize> {
    std::fs::read_to_string("/proc/self/maps").ok().map(|m| m.lines().count())
}

/// Replaying a graph must not make the driver compile anything: Mesa 22's lavapipe recompiled the
/// split-K GEMM at every dispatch (inlining its uniform row count) and never freed the code, 11 MiB
/// a control step of the tiny preset, until shaders/gemm.wgsl hid that bound (docs/RELIABILITY.md).
#[test]
fn replays_compile_nothing_and_keep_the_process_mappings_flat() {
    use worldtokens_engine::probe;
    for setup in [Setup::Features, Setup::Unchecked] {
        let e = engine(setup);
        let graphs = [
            ("gemv m=1", probe::gemm_graph(e, 1, 256, 256, DType::BF16).unwrap()),
            ("gemv m=4", probe::gemm_graph(e, 4, 256, 256, DType::F16).unwrap()),
            ("gemv m=8", probe::gemm_graph(e, 8, 512, 128, DType::F32).unwrap()),
            ("gemm m=64", probe::gemm_graph(e, 64, 256, 256, DType::BF16).unwrap()),
            ("attention", probe::attention_graph(e, &("a", 64, 64, 4, 2, 32, true, None)).unwrap()),
        ];
        for (what, g) in &graphs {
            for _ in 0..3 {
                g.run().unwrap();
            }
            let Some(before) = mappings() else { return };
            for _ in 0..40 {
                g.run().unwrap();
            }
            let grew = mappings().unwrap() - before;
            assert!(
                grew <= 2,
                "{what} [{}]: 40 replays added {grew} mappings (the driver compiled code)",
                setup.name()
            );
        }
    }
}
