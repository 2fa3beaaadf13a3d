//! What a graph says about one replay: its dispatches, passes and submits, the bytes of model
//! parameters its dispatches bind (activations and inputs excluded), and the host's timings.

mod common;

use common::each;
use worldtokens_engine::kernels;
use worldtokens_engine::DType;

#[test]
fn stats_count_dispatches_and_weight_bytes() {
    each(|e| {
        let x = e.upload("x", &[4, 20], &[0.5; 80]).unwrap();
        // 20 columns are stored padded to 24: the padded rows are what a dispatch binds.
        let w = e.upload_weight("w", &[8, 20], DType::BF16, &[0.25; 160]).unwrap();
        let b = e.upload_parameter("b", &[8], &[1.0; 8]).unwrap();
        let y = e.zeros("y", &[4, 8]).unwrap();
        let z = e.zeros("z", &[4, 8]).unwrap();
        assert!(w.is_weight() && b.is_weight() && !x.is_weight() && !y.is_weight());
        let mut rec = e.recorder();
        kernels::Linear { bias: Some(&b), ..kernels::Linear::new(&x, &w, &y) }.record(&mut rec).unwrap();
        kernels::Linear::new(&x, &w, &z).record(&mut rec).unwrap();
        kernels::copy(&mut rec, &y, &z).unwrap();
        let g = rec.finish().unwrap();
        let s = g.stats();
        assert_eq!((s.dispatches, s.compute_passes, s.submits), (g.len(), 1, 1));
        let matrix = (7 * 24 + 20) * 2;
        assert_eq!(s.weight_bytes as usize, 2 * matrix + 8 * 4, "W twice, the bias once");
        let r = g.run().unwrap();
        assert!(r.encode_ms >= 0.0 && r.submit_ms >= 0.0 && r.encode_ms + r.submit_ms <= r.wall_ms);
    });
}
