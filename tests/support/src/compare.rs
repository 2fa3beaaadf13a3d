//! The one way the tests compare numbers. Every element is checked, and a non-finite value where
//! the reference is finite fails whatever the bound: `f32::max` ignores NaN, so a
//! `fold(0, |m, e| m.max(e))` error measure would pass an output that is all NaN.

/// The worst element of a comparison: its index, its error and that error over its bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Worst {
    pub index: usize,
    pub err: f64,
    pub ratio: f64,
}

/// Whether `got` stands for the non-finite reference `want`: NaN for NaN, the same infinity.
fn same_non_finite(got: f64, want: f64) -> bool {
    if want.is_nan() {
        got.is_nan()
    } else {
        got == want
    }
}

/// Assert `|got[i] − want[i]| ≤ bound(i)` for every element. Where the reference is NaN or ±inf,
/// `got` must be NaN or the same infinity; where it is finite, a non-finite `got` fails.
pub fn assert_close<W: Copy + Into<f64>>(what: &str, got: &[f32], want: &[W], bound: impl Fn(usize) -> f64) -> Worst {
    assert_eq!(got.len(), want.len(), "{what}: {} values, the reference has {}", got.len(), want.len());
    let mut worst = Worst { index: 0, err: 0.0, ratio: 0.0 };
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let (g, w) = (g as f64, w.into());
        if !w.is_finite() {
            assert!(same_non_finite(g, w), "{what}: element {i}: got {g}, want {w}");
            continue;
        }
        assert!(g.is_finite(), "{what}: element {i}: got {g}, want {w}");
        let (err, b) = ((g - w).abs(), bound(i));
        assert!(err <= b, "{what}: element {i}: got {g} want {w} (|err| {err:e} > bound {b:e})");
        let ratio = if b > 0.0 { err / b } else { 0.0 };
        if ratio > worst.ratio || (worst.ratio == 0.0 && err > worst.err) {
            worst = Worst { index: i, err, ratio };
        }
    }
    worst
}

/// Absolute-or-relative bound, element-wise: |got − want| ≤ atol + rtol·|want|.
pub fn assert_allclose<W: Copy + Into<f64>>(what: &str, got: &[f32], want: &[W], atol: f64, rtol: f64) -> Worst {
    assert_close(what, got, want, |i| atol + rtol * want[i].into().abs())
}

/// Root mean square of the reference (its typical magnitude).
pub fn rms<W: Copy + Into<f64>>(want: &[W]) -> f64 {
    (want.iter().map(|&w| w.into().powi(2)).sum::<f64>() / want.len().max(1) as f64).sqrt()
}

/// The model fixtures' error measure: max |got − want| over the RMS of the reference, so a bound
/// is a fraction of a typical element (dividing by the largest reference value instead lets an
/// outlier loosen every bound). Infinite when any `got` is non-finite where `want` is finite.
pub fn err_over_rms<W: Copy + Into<f64>>(got: &[f32], want: &[W]) -> f64 {
    assert_eq!(got.len(), want.len(), "{} values, the reference has {}", got.len(), want.len());
    let mut max = 0.0f64;
    for (&g, &w) in got.iter().zip(want) {
        let (g, w) = (g as f64, w.into());
        if !w.is_finite() {
            if !same_non_finite(g, w) {
                return f64::INFINITY;
            }
        } else if !g.is_finite() {
            return f64::INFINITY;
        } else {
            max = max.max((g - w).abs());
        }
    }
    let scale = rms(want);
    if max == 0.0 {
        0.0
    } else {
        max / scale
    }
}

/// Assert `err_over_rms(got, want) ≤ bound` and return the measured value. Prints it (run with
/// `--nocapture` to see the figures the README quotes).
pub fn assert_err_over_rms<W: Copy + Into<f64>>(what: &str, got: &[f32], want: &[W], bound: f64) -> f64 {
    let err = err_over_rms(got, want);
    eprintln!("{what}: max error / RMS {err:.2e} (bound {bound:.1e})");
    assert!(err <= bound, "{what}: max error / RMS of the reference {err:e} > {bound:e}");
    err
}

/// The bound on `err_over_rms` (max |engine − reference| / RMS of the reference) with f32 weights,
/// for every model fixture: the engine and the references then differ only in the order of f32
/// roundings. Measured on lavapipe in all three configurations (`cargo test -p worldtokens-models
/// -- --nocapture`): at most 5.6e-6 (tiny-a's normed hidden state), world tokens 2.9e-6, velocities
/// 5.4e-6, actions 1.7e-6. 2e-5 leaves about 3.5× for other adapters' summation orders; GELU-erf
/// computed in its tanh form (a difference of at most 4.6e-4 per activation) moves them by 2.2e-4
/// (actions) to 1.1e-3 (hidden states), 10× the bound or more (docs/DESIGN.md, "Testing").
pub const F32_BOUND: f64 = 2e-5;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_fail() {
        let want = [1.0f32, 2.0, 3.0];
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let got = [1.0, bad, 3.0];
            assert_eq!(err_over_rms(&got, &want), f64::INFINITY, "{bad}");
            let r = std::panic::catch_unwind(|| assert_allclose("x", &got, &want, 1e30, 1e30));
            assert!(r.is_err(), "{bad} passed an element-wise comparison");
        }
        // Non-finite references are matched in kind.
        let want = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
        assert_allclose("specials", &want, &want, 0.0, 0.0);
        assert_eq!(err_over_rms(&want, &want), 0.0);
        assert!(std::panic::catch_unwind(|| assert_allclose("x", &[0.0, f32::INFINITY, 0.0], &want, 1.0, 0.0)).is_err());
        assert!(std::panic::catch_unwind(|| assert_allclose(
            "x",
            &[f32::NAN, f32::NEG_INFINITY, f32::NEG_INFINITY],
            &want,
            1.0,
            0.0
        ))
        .is_err());
    }

    #[test]
    fn bounds_are_element_wise_and_rms_relative() {
        let want = [0.0f64, 10.0];
        let w = assert_allclose("ok", &[0.5, 11.0], &want, 0.5, 0.05);
        assert_eq!((w.index, w.err), (0, 0.5));
        assert!(std::panic::catch_unwind(|| assert_allclose("x", &[0.6, 10.0], &want, 0.5, 0.05)).is_err());
        // RMS of [3, 4, 0, 0] is 2.5: an error of 0.5 is 0.2 of it.
        assert!((err_over_rms(&[3.0, 4.5, 0.0, 0.0], &[3.0f32, 4.0, 0.0, 0.0]) - 0.2).abs() < 1e-12);
    }
}
