//! Huffman tables (jdhuff.c): the tables as a DHT segment defines them, their expansion for
//! decoding with libjpeg's checks (jpeg_make_d_derived_tbl), and the standard Annex K tables that
//! libjpeg falls back to for a sequential scan whose file never defined slot 0 or 1 (as
//! Motion-JPEG frames expect). The bit reader that decodes with them is in `bits.rs`.

use super::error::{invalid, Result};

#[derive(Clone)]
pub(super) struct HuffSpec {
    pub(super) counts: [u8; 16],
    pub(super) symbols: Vec<u8>,
}

/// Bits looked up at once; longer codes take the canonical-code walk.
pub(super) const LOOKUP_BITS: u32 = 9;

/// A Huffman table expanded for decoding.
pub(super) struct Huffman {
    /// Indexed by the next LOOKUP_BITS bits: (code length << 8) | symbol, or 0 for a longer code.
    pub(super) lookup: [u16; 1 << LOOKUP_BITS],
    /// Largest code of each length (index 1..=16), -1 where there is none.
    pub(super) maxcode: [i32; 17],
    /// Symbol index of the first code of each length, minus that code.
    pub(super) valoffset: [i32; 17],
    pub(super) symbols: [u8; 256],
}

impl Huffman {
    /// Expand a table as libjpeg's jpeg_make_d_derived_tbl does, with its checks: at most 256
    /// codes, counts that form a valid prefix code, DC symbols at most 15.
    pub(super) fn build(spec: &HuffSpec, dc: bool) -> Result<Huffman> {
        let mut sizes = Vec::with_capacity(256);
        for (i, &n) in spec.counts.iter().enumerate() {
            for _ in 0..n {
                sizes.push(i as u32 + 1);
            }
        }
        if sizes.len() > 256 || sizes.len() > spec.symbols.len() {
            return invalid("bad Huffman table (more than 256 codes)");
        }
        let mut codes = Vec::with_capacity(sizes.len());
        let mut code = 0u32;
        let mut p = 0;
        let mut si = sizes.first().copied().unwrap_or(1);
        while p < sizes.len() {
            while p < sizes.len() && sizes[p] == si {
                codes.push(code);
                code += 1;
                p += 1;
            }
            if code >= 1 << si {
                return invalid("bad Huffman table (code lengths overflow)");
            }
            code <<= 1;
            si += 1;
        }
        let mut t = Huffman { lookup: [0; 1 << LOOKUP_BITS], maxcode: [-1; 17], valoffset: [0; 17], symbols: [0; 256] };
        t.symbols[..sizes.len()].copy_from_slice(&spec.symbols[..sizes.len()]);
        let mut p = 0usize;
        for l in 1..=16usize {
            let n = spec.counts[l - 1] as usize;
            if n > 0 {
                t.valoffset[l] = p as i32 - codes[p] as i32;
                p += n;
                t.maxcode[l] = codes[p - 1] as i32;
            }
        }
        for (k, (&len, &c)) in sizes.iter().zip(&codes).enumerate() {
            if len > LOOKUP_BITS {
                break;
            }
            let shift = LOOKUP_BITS - len;
            let first = (c << shift) as usize;
            for e in &mut t.lookup[first..first + (1 << shift)] {
                *e = ((len as u16) << 8) | t.symbols[k] as u16;
            }
        }
        if dc && t.symbols[..sizes.len()].iter().any(|&s| s > 15) {
            return invalid("bad Huffman table (DC symbol over 15)");
        }
        Ok(t)
    }
}

/// The standard Huffman tables of the JPEG specification (Annex K.3): (code counts per length
/// 1..=16, symbols). libjpeg installs them in slots 0 and 1 when a file defines none there.
const STD_DC_LUMA: ([u8; 16], &[u8]) =
    ([0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0], &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]);
const STD_DC_CHROMA: ([u8; 16], &[u8]) =
    ([0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0], &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]);
const STD_AC_LUMA: ([u8; 16], &[u8]) = (
    [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d],
    &[
        0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07, 0x22, 0x71,
        0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72,
        0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37,
        0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59,
        0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83,
        0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3,
        0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
        0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
        0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
);
const STD_AC_CHROMA: ([u8; 16], &[u8]) = (
    [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77],
    &[
        0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71, 0x13, 0x22,
        0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1,
        0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36,
        0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58,
        0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a,
        0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a,
        0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba,
        0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
        0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
);

/// The table in `slot`, or for a sequential scan libjpeg's standard one where slot 0 or 1 was
/// never defined (its progressive decoder has no such default).
pub(super) fn huff_spec(specs: &[Option<HuffSpec>; 4], slot: usize, ac: bool, sequential: bool) -> Result<HuffSpec> {
    if slot >= 4 {
        return invalid(format!("scan uses Huffman table {slot} (at most 4)"));
    }
    if let Some(s) = &specs[slot] {
        return Ok(s.clone());
    }
    if !sequential {
        return invalid(format!("Huffman table {slot} is not defined"));
    }
    let std = match (ac, slot) {
        (false, 0) => STD_DC_LUMA,
        (false, 1) => STD_DC_CHROMA,
        (true, 0) => STD_AC_LUMA,
        (true, 1) => STD_AC_CHROMA,
        _ => return invalid(format!("Huffman table {slot} is not defined")),
    };
    Ok(HuffSpec { counts: std.0, symbols: std.1.to_vec() })
}
