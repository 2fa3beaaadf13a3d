//! The norms' non-finite flag: raised for a NaN, an infinity or statistics that overflow, in any
//! row, for LayerNorm, RMSNorm and AdaLN alike; never raised for finite rows; and the normalized
//! output is unchanged by the check.

mod common;

use common::each;
use worldtokens_engine::kernels::{self, FiniteFlag, Modulation, Norm, NormKind};
use worldtokens_engine::rng::SplitMix64;

#[test]
fn norms_flag_non_finite_rows() {
    each(|e| {
        let (rows, cols) = (5, 37);
        let clean = SplitMix64::new(3).vec(rows * cols, 2.0);
        let scale = e.upload("scale", &[1, 2 * cols], &SplitMix64::new(4).vec(2 * cols, 0.5)).unwrap();
        let w = e.upload_parameter("w", &[cols], &vec![1.5; cols]).unwrap();
        let cases: [(&str, Option<(usize, f32)>); 5] = [
            ("finite", None),
            ("NaN", Some((2 * cols + 7, f32::NAN))),
            ("+inf", Some((cols, f32::INFINITY))),
            ("-inf", Some((4 * cols + 36, f32::NEG_INFINITY))),
            ("overflowing squares", Some((3 * cols, 3.0e38))),
        ];
        for (what, poison) in cases {
            let mut data = clean.clone();
            if let Some((i, v)) = poison {
                data[i] = v;
            }
            let x = e.upload("x", &[rows, cols], &data).unwrap();
            let flags = e.upload("flags", &[4], &[0.0; 4]).unwrap();
            let ys: Vec<_> = (0..3).map(|i| e.zeros(&format!("y{i}"), &[rows, cols]).unwrap()).collect();
            let plain = e.zeros("plain", &[rows, cols]).unwrap();
            let modulation = Some(Modulation {
                scale: &scale.slice_cols(0, cols).unwrap(),
                shift: &scale.slice_cols(cols, cols).unwrap(),
            });
            let norms = [
                Norm { kind: NormKind::Layer, eps: 1e-5, weight: Some(&w), bias: None, modulation: None },
                Norm { kind: NormKind::Rms, eps: 1e-6, weight: Some(&w), bias: None, modulation: None },
                Norm { kind: NormKind::Layer, eps: 1e-6, weight: None, bias: None, modulation },
            ];
            let mut rec = e.recorder();
            for (slot, (n, y)) in norms.iter().zip(&ys).enumerate() {
                kernels::norm_flagged(&mut rec, n, &x, y, Some(FiniteFlag { flags: &flags, slot })).unwrap();
            }
            kernels::norm(&mut rec, &norms[0], &x, &plain).unwrap();
            let (fo, yo, po) = (rec.output(&flags).unwrap(), rec.output(&ys[0]).unwrap(), rec.output(&plain).unwrap());
            let r = rec.finish().unwrap().run().unwrap();
            let want = if poison.is_some() { 1.0 } else { 0.0 };
            assert_eq!(r.outputs[fo], [want, want, want, 0.0], "{what}: one flag per norm, slot 3 untouched");
            let same = r.outputs[yo].iter().zip(&r.outputs[po]).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{what}: the checked norm's output equals the unchecked one bit for bit");
        }
    });
}
