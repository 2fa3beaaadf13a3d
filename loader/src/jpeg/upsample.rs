//! Chroma upsampling (jdsample.c, with jdmainct.c's context rows): the default
//! `do_fancy_upsampling`, i.e. triangle filters — h2v1 (3:1 weights, biases 1 and 2, >> 2),
//! h1v2 (biases 1 above and 2 below), h2v2 (3:1 both ways on column sums, biases 8 and 7, >> 4)
//! — with edge columns and rows repeated at the component's own (downsampled) width and height.
//! When the subsampled component is at most 2 samples wide, libjpeg switches h2v1 and h2v2 to
//! plain replication, and so does this. Full-size components are copied. The merged upsampler is
//! never used with fancy upsampling, so it is not needed.

use super::frame::Component;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum Upsampler {
    /// Full size: copied.
    Full,
    /// 2:1 horizontally, triangle filter.
    H2V1Fancy,
    /// 1:2 vertically, triangle filter.
    H1V2Fancy,
    /// 2:1 both ways, triangle filter.
    H2V2Fancy,
    /// Plain replication by (horizontal, vertical) factors — libjpeg's choice for components at
    /// most 2 samples wide.
    Replicate(usize, usize),
}

impl Upsampler {
    pub(super) fn new(c: &Component, hmax: usize, vmax: usize) -> Self {
        match (hmax / c.h, vmax / c.v) {
            (1, 1) => Upsampler::Full,
            (2, 1) if c.dw > 2 => Upsampler::H2V1Fancy,
            (1, 2) => Upsampler::H1V2Fancy,
            (2, 2) if c.dw > 2 => Upsampler::H2V2Fancy,
            (fx, fy) => Upsampler::Replicate(fx, fy),
        }
    }

    /// Output row `y` of component `c` at full resolution (at least `w` samples): a row of the
    /// plane itself for a full-size component, else built in `scratch` (2 · dw + w long).
    pub(super) fn row<'s>(
        &self,
        c: &'s Component,
        y: usize,
        w: usize,
        scratch: &'s mut [u8],
        colsum: &mut [i32],
    ) -> &'s [u8] {
        let plane = |r: usize| &c.plane[r * c.stride..(r + 1) * c.stride];
        let dw = c.dw;
        match *self {
            Upsampler::Full => &plane(y)[..w],
            Upsampler::Replicate(fx, fy) => {
                let src = plane(y / fy);
                for (x, o) in scratch[..w].iter_mut().enumerate() {
                    *o = src[x / fx];
                }
                &scratch[..w]
            }
            Upsampler::H2V1Fancy => {
                let src = &plane(y)[..dw];
                for (i, o) in colsum[..dw].iter_mut().enumerate() {
                    *o = src[i] as i32;
                }
                fancy_h2(&colsum[..dw], &mut scratch[..2 * dw], 3, 1, 2, 2);
                &scratch[..w]
            }
            Upsampler::H1V2Fancy => {
                let r = y / 2;
                let (far, bias) = if y & 1 == 0 { (r.saturating_sub(1), 1) } else { ((r + 1).min(c.dh - 1), 2) };
                let (near, far) = (&plane(r)[..w], &plane(far)[..w]);
                for ((o, &a), &b) in scratch[..w].iter_mut().zip(near).zip(far) {
                    *o = ((3 * a as i32 + b as i32 + bias) >> 2) as u8;
                }
                &scratch[..w]
            }
            Upsampler::H2V2Fancy => {
                let r = y / 2;
                let far = if y & 1 == 0 { r.saturating_sub(1) } else { (r + 1).min(c.dh - 1) };
                let (near, far) = (&plane(r)[..dw], &plane(far)[..dw]);
                for ((o, &a), &b) in colsum[..dw].iter_mut().zip(near).zip(far) {
                    *o = 3 * a as i32 + b as i32;
                }
                fancy_h2(&colsum[..dw], &mut scratch[..2 * dw], 3, 8, 7, 4);
                &scratch[..w]
            }
        }
    }
}

/// The horizontal triangle filter of libjpeg's fancy upsamplers over `v` (dw ≥ 2 values):
/// out[2i] = (3·v[i] + v[i−1] + left) >> shift, out[2i+1] = (3·v[i] + v[i+1] + right) >> shift, with
/// the neighbours beyond the ends replaced by the end values themselves.
#[inline]
fn fancy_h2(v: &[i32], out: &mut [u8], three: i32, left: i32, right: i32, shift: u32) {
    let n = v.len();
    debug_assert!(n >= 2 && out.len() == 2 * n);
    out[0] = ((three * v[0] + v[0] + left) >> shift) as u8;
    out[1] = ((three * v[0] + v[1] + right) >> shift) as u8;
    for (o, t) in out[2..2 * n - 2].chunks_exact_mut(2).zip(v.windows(3)) {
        let cur = three * t[1];
        o[0] = ((cur + t[0] + left) >> shift) as u8;
        o[1] = ((cur + t[2] + right) >> shift) as u8;
    }
    out[2 * n - 2] = ((three * v[n - 1] + v[n - 2] + left) >> shift) as u8;
    out[2 * n - 1] = ((three * v[n - 1] + v[n - 1] + right) >> shift) as u8;
}
