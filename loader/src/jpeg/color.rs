//! Colour conversion (jdcolor.c): which colour space the file is in, by libjpeg's guess, and the
//! conversion of one row to RGB. YCbCr uses `ycc_rgb_convert`'s arithmetic (FIX() constants at 16
//! fractional bits, ONE_HALF rounding, arithmetic right shifts) and clamping to 0..=255.
//! Grayscale is replicated to RGB (Pillow's `convert("RGB")` of an "L" image); a 3-component
//! file that libjpeg takes as RGB (Adobe transform 0, or component ids 'R','G','B' without a
//! JFIF marker) is passed through unconverted.

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum ColorSpace {
    Gray,
    YCbCr,
    Rgb,
}

impl ColorSpace {
    /// libjpeg's guess of the colour space once the header is complete (at the first SOS), from
    /// the frame's component ids and the JFIF and Adobe markers seen before it.
    pub(super) fn guess(ids: &[u8], saw_jfif: bool, adobe_transform: Option<u8>) -> ColorSpace {
        if ids.len() == 1 {
            ColorSpace::Gray
        } else if saw_jfif {
            ColorSpace::YCbCr
        } else if let Some(t) = adobe_transform {
            if t == 0 {
                ColorSpace::Rgb
            } else {
                ColorSpace::YCbCr
            }
        } else if ids == b"RGB" {
            ColorSpace::Rgb
        } else {
            ColorSpace::YCbCr
        }
    }

    /// One output row of interleaved RGB from the component rows at full resolution (`rows[0]`
    /// only for grayscale); `planar` is scratch of 3 · width.
    pub(super) fn to_rgb_row(self, rows: &[&[u8]; 3], out: &mut [u8], planar: &mut [u8]) {
        match self {
            ColorSpace::Gray => {
                for (px, &g) in out.chunks_exact_mut(3).zip(rows[0]) {
                    px.fill(g);
                }
            }
            ColorSpace::Rgb => {
                for (((px, &r), &g), &b) in out.chunks_exact_mut(3).zip(rows[0]).zip(rows[1]).zip(rows[2]) {
                    px.copy_from_slice(&[r, g, b]);
                }
            }
            ColorSpace::YCbCr => ycc_to_rgb_row(rows[0], rows[1], rows[2], out, planar),
        }
    }
}

const SCALEBITS: u32 = 16;
const ONE_HALF: i32 = 1 << (SCALEBITS - 1);

/// libjpeg's FIX(): the constant at 16 fractional bits, rounded.
const fn fix(x: f64) -> i32 {
    (x * (1u32 << SCALEBITS) as f64 + 0.5) as i32
}

const FIX_1_40200: i32 = fix(1.40200);
const FIX_1_77200: i32 = fix(1.77200);
const FIX_0_71414: i32 = fix(0.71414);
const FIX_0_34414: i32 = fix(0.34414);

/// One row of YCbCr → RGB. libjpeg looks the chroma terms up in tables built from exactly these
/// expressions (Cr→R and Cb→B rounded with ONE_HALF, the two G terms summed at full precision
/// with one ONE_HALF, then shifted), so computing them inline gives the same values.
fn ycc_to_rgb_row(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8], planar: &mut [u8]) {
    let w = y.len();
    let (r, rest) = planar.split_at_mut(w);
    let (g, b) = rest.split_at_mut(w);
    let b = &mut b[..w];
    for ((((&yy, &cb), &cr), r), (g, b)) in y.iter().zip(cb).zip(cr).zip(r.iter_mut()).zip(g.iter_mut().zip(b)) {
        let (yy, cb, cr) = (yy as i32, cb as i32 - 128, cr as i32 - 128);
        *r = clamp_u8(yy + ((FIX_1_40200 * cr + ONE_HALF) >> SCALEBITS));
        *g = clamp_u8(yy + ((-FIX_0_34414 * cb + ONE_HALF - FIX_0_71414 * cr) >> SCALEBITS));
        *b = clamp_u8(yy + ((FIX_1_77200 * cb + ONE_HALF) >> SCALEBITS));
    }
    let (r, g, b) = (&planar[..w], &planar[w..2 * w], &planar[2 * w..3 * w]);
    for (((px, &r), &g), &b) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
        px.copy_from_slice(&[r, g, b]);
    }
}

#[inline(always)]
fn clamp_u8(x: i32) -> u8 {
    x.clamp(0, 255) as u8
}
