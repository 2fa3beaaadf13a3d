//! Dequantization and inverse DCT: `jpeg_idct_islow` (jidctint.c: 13-bit constants, two passes,
//! PASS1_BITS = 2, descale by rounding shifts) in the exact form of libjpeg-turbo's SSE2/AVX2
//! code, which is what Pillow runs on x86-64: 16-bit dequantization products, 16-bit sums where
//! that code adds 16-bit lanes, 16-bit saturation between the passes, and a final clamp to
//! 0..=255. Its own file because this arithmetic is what makes the decoder bit-exact; nothing
//! here may be "simplified".

const FIX_0_298631336: i32 = 2446;
const FIX_0_390180644: i32 = 3196;
const FIX_0_541196100: i32 = 4433;
const FIX_0_765366865: i32 = 6270;
const FIX_0_899976223: i32 = 7373;
const FIX_1_175875602: i32 = 9633;
const FIX_1_501321110: i32 = 12299;
const FIX_1_847759065: i32 = 15137;
const FIX_1_961570560: i32 = 16069;
const FIX_2_053119869: i32 = 16819;
const FIX_2_562915447: i32 = 20995;
const FIX_3_072711026: i32 = 25172;
const CONST_BITS: u32 = 13;
const PASS1_BITS: u32 = 2;

/// One 8-point pass on 16-bit inputs, returning the eight outputs descaled by `shift` (with
/// rounding) before saturation. The arithmetic is that of the SIMD code: the sums in0 ± in4,
/// in7 + in3 and in5 + in1 wrap at 16 bits, products and the rest are 32-bit (wrapping).
#[inline(always)]
fn idct_1d(i: [i16; 8], shift: u32) -> [i32; 8] {
    let m = |a: i32, b: i32| a.wrapping_mul(b);
    // Even part.
    let (z2, z3) = (i[2] as i32, i[6] as i32);
    let tmp2 = m(z2, FIX_0_541196100).wrapping_add(m(z3, FIX_0_541196100 - FIX_1_847759065));
    let tmp3 = m(z2, FIX_0_541196100 + FIX_0_765366865).wrapping_add(m(z3, FIX_0_541196100));
    let tmp0 = (i[0].wrapping_add(i[4]) as i32) << CONST_BITS;
    let tmp1 = (i[0].wrapping_sub(i[4]) as i32) << CONST_BITS;
    let tmp10 = tmp0.wrapping_add(tmp3);
    let tmp13 = tmp0.wrapping_sub(tmp3);
    let tmp11 = tmp1.wrapping_add(tmp2);
    let tmp12 = tmp1.wrapping_sub(tmp2);
    // Odd part (inputs 7, 5, 3, 1).
    let (t0, t1, t2, t3) = (i[7] as i32, i[5] as i32, i[3] as i32, i[1] as i32);
    let z3 = i[7].wrapping_add(i[3]) as i32;
    let z4 = i[5].wrapping_add(i[1]) as i32;
    let z3s = m(z3, FIX_1_175875602 - FIX_1_961570560).wrapping_add(m(z4, FIX_1_175875602));
    let z4s = m(z3, FIX_1_175875602).wrapping_add(m(z4, FIX_1_175875602 - FIX_0_390180644));
    let o0 = m(t0, FIX_0_298631336 - FIX_0_899976223).wrapping_add(m(t3, -FIX_0_899976223)).wrapping_add(z3s);
    let o1 = m(t1, FIX_2_053119869 - FIX_2_562915447).wrapping_add(m(t2, -FIX_2_562915447)).wrapping_add(z4s);
    let o2 = m(t1, -FIX_2_562915447).wrapping_add(m(t2, FIX_3_072711026 - FIX_2_562915447)).wrapping_add(z3s);
    let o3 = m(t0, -FIX_0_899976223).wrapping_add(m(t3, FIX_1_501321110 - FIX_0_899976223)).wrapping_add(z4s);
    let round = 1i32 << (shift - 1);
    let d = |x: i32| x.wrapping_add(round) >> shift;
    [
        d(tmp10.wrapping_add(o3)),
        d(tmp11.wrapping_add(o2)),
        d(tmp12.wrapping_add(o1)),
        d(tmp13.wrapping_add(o0)),
        d(tmp13.wrapping_sub(o0)),
        d(tmp12.wrapping_sub(o1)),
        d(tmp11.wrapping_sub(o2)),
        d(tmp10.wrapping_sub(o3)),
    ]
}

#[inline(always)]
fn sat16(x: i32) -> i16 {
    x.clamp(i16::MIN as i32, i16::MAX as i32) as i16
}

/// `idct_1d` on eight independent lanes: `i[k][lane]` is input k of each lane, and so is the
/// result. Written lane-wise so that the compiler vectorizes it.
#[inline(always)]
fn idct_lanes(i: &[[i16; 8]; 8], shift: u32) -> [[i32; 8]; 8] {
    let mut o = [[0i32; 8]; 8];
    for l in 0..8 {
        let r = idct_1d([i[0][l], i[1][l], i[2][l], i[3][l], i[4][l], i[5][l], i[6][l], i[7][l]], shift);
        for k in 0..8 {
            o[k][l] = r[k];
        }
    }
    o
}

#[inline(always)]
fn to_sample(x: i32) -> u8 {
    // The SIMD code saturates to a signed byte and recentres: a clamp to 0..=255.
    (x.clamp(-128, 127) + 128) as u8
}

/// Dequantize and inverse-transform one block (natural order) into `out` (8 rows of `stride`).
pub(super) fn idct_islow(coef: &[i16; 64], quant: &[i16; 64], out: &mut [u8], stride: usize) {
    let descale2 = CONST_BITS + PASS1_BITS + 3;
    if coef[8..].iter().all(|&c| c == 0) {
        // The SIMD code's shortcut when rows 1..7 of the whole block are zero: pass 1 gives each
        // column its DC term << PASS1_BITS, in 16-bit arithmetic, so all rows of the workspace
        // are equal and so are all output rows.
        let mut row = [0i16; 8];
        for c in 0..8 {
            row[c] = coef[c].wrapping_mul(quant[c]).wrapping_shl(PASS1_BITS);
        }
        let mut px = [0u8; 8];
        if row[1..].iter().all(|&v| v == 0) {
            // DC only: the row pass reduces exactly to (in0 · 2^13 + 2^17) >> 18 = (in0 + 16) >> 5.
            px = [to_sample((row[0] as i32 + 16) >> 5); 8];
        } else {
            let o = idct_1d(row, descale2);
            for c in 0..8 {
                px[c] = to_sample(o[c]);
            }
        }
        for r in 0..8 {
            out[r * stride..r * stride + 8].copy_from_slice(&px);
        }
        return;
    }
    // Pass 1: columns (lanes) over the rows of coefficients, saturated to 16 bits.
    let mut inp = [[0i16; 8]; 8];
    for k in 0..8 {
        for c in 0..8 {
            inp[k][c] = coef[k * 8 + c].wrapping_mul(quant[k * 8 + c]);
        }
    }
    let ws = idct_lanes(&inp, CONST_BITS - PASS1_BITS);
    // Pass 2: rows, as lanes of the transposed workspace, descaled by CONST_BITS + PASS1_BITS + 3.
    let mut t = [[0i16; 8]; 8];
    for r in 0..8 {
        for c in 0..8 {
            t[c][r] = sat16(ws[r][c]);
        }
    }
    let o = idct_lanes(&t, descale2);
    for r in 0..8 {
        let dst = &mut out[r * stride..r * stride + 8];
        for c in 0..8 {
            dst[c] = to_sample(o[c][r]);
        }
    }
}
