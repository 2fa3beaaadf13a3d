//! A JPEG decoder (Huffman-coded: baseline, extended, progressive) whose RGB output is
//! bit-identical to Pillow's `Image.open(f).convert("RGB")` (Pillow 13.0.0, which decodes with its
//! bundled libjpeg-turbo 3.x at the library defaults).
//!
//! Why a decoder of our own: the policy's reference preprocessing starts from Pillow's decode, and
//! the `image` crate (zune-jpeg) differs from it by up to 7 LSB per channel on 4:2:0 files (3 on
//! 4:4:4); `jpeg-decoder` by up to 3. Those differences survive the resize and change the vision
//! tokens. What has to match is libjpeg-turbo's default decompression (islow IDCT, fancy
//! upsampling, block smoothing on), which this module reimplements (the algorithms and
//! constants, not the code):
//!
//! * **Entropy decoding** (jdhuff.c): Huffman tables checked and expanded as libjpeg does (a
//!   missing table 0 or 1 falls back to the standard Annex K tables, as Motion-JPEG frames
//!   expect); DC predictions in `int`, coefficients stored as 16-bit; restart intervals. Damaged
//!   data is handled the way libjpeg handles it, since Pillow only warns: a bit pattern matching
//!   no code reads as symbol 0 after 17 bits; a scan that runs into a marker early reads zero
//!   bits, and the rest of that restart interval (or scan) is left as all-zero blocks, i.e. flat
//!   gray; a wrong restart marker goes through jpeg_resync_to_restart's choices.
//! * **Dequantization and IDCT**: `jpeg_idct_islow` (jidctint.c: 13-bit constants, two passes,
//!   PASS1_BITS = 2, descale by rounding shifts) in the exact form of libjpeg-turbo's SSE2/AVX2
//!   code, which is what Pillow runs on x86-64: 16-bit dequantization products, 16-bit sums where
//!   that code adds 16-bit lanes, 16-bit saturation between the passes, and a final clamp to
//!   0..=255. For coefficients a real encoder produces this equals the C routine (whose
//!   "range-limit" table is the same clamp over the values that can occur); for adversarial
//!   coefficients it still equals what Pillow computes (fixture `hand_extreme_sof1`).
//! * **Upsampling** (jdsample.c, with jdmainct.c's context rows): the default
//!   `do_fancy_upsampling`, i.e. triangle filters — h2v1 (3:1 weights, biases 1 and 2, >> 2),
//!   h1v2 (biases 1 above and 2 below), h2v2 (3:1 both ways on column sums, biases 8 and 7, >> 4)
//!   — with edge columns and rows repeated at the component's own (downsampled) width and height.
//!   When the subsampled component is at most 2 samples wide, libjpeg switches h2v1 and h2v2 to
//!   plain replication, and so does this. Full-size components are copied. The merged
//!   upsampler is never used with fancy upsampling, so it is not needed.
//! * **Colour conversion** (jdcolor.c): `ycc_rgb_convert`'s arithmetic (FIX() constants at 16
//!   fractional bits, ONE_HALF rounding, arithmetic right shifts) and clamping to 0..=255.
//!   Grayscale is replicated to RGB (Pillow's `convert("RGB")` of an "L" image); a 3-component
//!   file that libjpeg takes as RGB (Adobe transform 0, or component ids 'R','G','B' without a
//!   JFIF marker) is passed through unconverted, using libjpeg's colour-space guess.
//! * **Progressive files** (jdphuff.c): DC and AC first and refinement scans with end-of-band
//!   runs, decoded into the coefficients that the same IDCT and upsampling then turn into pixels
//!   (libjpeg reads all scans before its first output row). libjpeg block-smooths a progressive
//!   image whose first AC coefficients stay at reduced precision (jdcoefct.c's smoothing_ok);
//!   that smoothing is not reimplemented, so such files (never those of a complete encoder
//!   script) are reported as unsupported.
//!
//! Scope: Huffman-coded JPEGs — baseline and extended sequential (SOF0, SOF1) and progressive
//! (SOF2) —, 8-bit, 1 or 3 components, sampling factors 1 or 2 on each axis (4:4:4, 4:2:2, 4:2:0,
//! 4:4:0 and mixtures), interleaved or not (components may come in separate scans), with DRI/RST,
//! APPn and COM segments skipped. EXIF orientation is ignored, as Pillow's plain `open` does.
//! Files of other kinds — lossless, hierarchical, arithmetic-coded, 12-bit, 4-component
//! (CMYK/YCCK), sampling factors 3 or 4, the block-smoothed progressive case above — are
//! reported as [`JpegError::Unsupported`] so the caller can decode them another way. Everything
//! else that is wrong is an error, never a panic; sizes are checked against [`Limits`] before
//! anything is allocated.
//!
//! Beyond the pixels, the file structure is read as libjpeg reads it (marker segments with its
//! checks and tolerances: stray bytes before a marker are skipped, an RSTn or TEM outside a scan
//! is ignored), and what Pillow refuses is refused: a file not starting FF D8 FF, a truncation
//! before the image data is complete. Once a single scan has covered every component, Pillow has
//! every row, and a file that ends early after that (a marker segment running past the end, no
//! EOI) still decodes, while an error libjpeg raises reading those last markers (a second frame
//! or scan header, a malformed table) fails it. On ~7,400 randomly damaged copies of the fixtures
//! (compared with the `pillow_differential` test in loader/tests/jpeg.rs) this decoder and Pillow
//! decoded or refused the same files and agreed on every pixel, except where [`Limits`] refused a
//! size Pillow accepts (and, on ~1,500 damaged progressive files, the block-smoothing cases left
//! to the fallback). Deliberately stricter: a component that appears in two sequential scans
//! (libjpeg decodes it again over the first one), and a file that ends inside or right after its
//! entropy-coded data without EOI — Pillow sometimes still returns such an image, depending on
//! how far libjpeg had read ahead; here it is always a truncation error.

use std::fmt;

/// Why a JPEG was not decoded.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JpegError {
    /// A well-formed JPEG of a kind this decoder leaves to another one (lossless, arithmetic
    /// coding, 12-bit samples, CMYK/YCCK, sampling factors 3 or 4, a progressive image libjpeg
    /// would block-smooth).
    Unsupported(String),
    /// Larger than the [`Limits`] allow.
    TooLarge(String),
    /// Not a decodable JPEG: truncated, corrupt or malformed.
    Invalid(String),
}

impl fmt::Display for JpegError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            JpegError::Unsupported(m) => write!(f, "unsupported JPEG: {m}"),
            JpegError::TooLarge(m) => write!(f, "JPEG too large: {m}"),
            JpegError::Invalid(m) => write!(f, "invalid JPEG: {m}"),
        }
    }
}

impl std::error::Error for JpegError {}

type Result<T> = std::result::Result<T, JpegError>;

fn invalid<T>(msg: impl Into<String>) -> Result<T> {
    Err(JpegError::Invalid(msg.into()))
}

fn unsupported<T>(msg: impl Into<String>) -> Result<T> {
    Err(JpegError::Unsupported(msg.into()))
}

/// Bounds checked against the frame header before any pixel memory is allocated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// The largest width and height accepted.
    pub max_side: u32,
    /// The most bytes the decoder may allocate for sample planes and the RGB output together.
    pub max_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_side: 16384, max_bytes: 1 << 30 }
    }
}

/// A decoded image: RGB8, rows top to bottom, pixels interleaved.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Decoded {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// Whether the bytes start like a JPEG (SOI marker).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.len() >= 2 && bytes[0] == 0xFF && bytes[1] == 0xD8
}

/// Decode a JPEG to RGB8 exactly as Pillow's `Image.open(f).convert("RGB")` does (see the module
/// documentation for what is covered).
pub fn decode_rgb(bytes: &[u8], limits: Limits) -> Result<Decoded> {
    Decoder::new(bytes, limits).run()
}

// ---------------------------------------------------------------------------------------------
// Tables and constants.

/// Zigzag position → natural (row-major) position.
const NATURAL: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6, 7, 14, 21,
    28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54,
    47, 55, 62, 63,
];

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

/// The most blocks one MCU of an interleaved scan may hold (libjpeg's D_MAX_BLOCKS_IN_MCU).
const MAX_BLOCKS_IN_MCU: usize = 10;

// ---------------------------------------------------------------------------------------------
// Huffman tables.

#[derive(Clone)]
struct HuffSpec {
    counts: [u8; 16],
    symbols: Vec<u8>,
}

/// Bits looked up at once; longer codes take the canonical-code walk.
const LOOKUP_BITS: u32 = 9;

/// A Huffman table expanded for decoding.
struct Huffman {
    /// Indexed by the next LOOKUP_BITS bits: (code length << 8) | symbol, or 0 for a longer code.
    lookup: [u16; 1 << LOOKUP_BITS],
    /// Largest code of each length (index 1..=16), -1 where there is none.
    maxcode: [i32; 17],
    /// Symbol index of the first code of each length, minus that code.
    valoffset: [i32; 17],
    symbols: [u8; 256],
}

impl Huffman {
    /// Expand a table as libjpeg's jpeg_make_d_derived_tbl does, with its checks: at most 256
    /// codes, counts that form a valid prefix code, DC symbols at most 15.
    fn build(spec: &HuffSpec, dc: bool) -> Result<Huffman> {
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

// ---------------------------------------------------------------------------------------------
// Entropy-coded data.

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum End {
    /// A marker (at `pos`) ends the segment.
    Marker,
    /// The file ends inside the segment.
    Eof,
}

/// MSB-first bit reader over entropy-coded bytes, undoing FF 00 stuffing. At a marker or the end
/// of the file it supplies zero bits, and notes whether any of them were actually consumed.
struct Bits<'a> {
    data: &'a [u8],
    /// Next byte to load; at a marker, the position of its first FF.
    pos: usize,
    /// Bit buffer, left-aligned: the next bit is bit 63.
    buf: u64,
    /// Bits in `buf`.
    nbits: u32,
    /// How many of those are real data (the rest are zero padding after `end`).
    real: u32,
    end: Option<End>,
    /// Padding bits were consumed (libjpeg's "insufficient data").
    overrun: bool,
}

impl<'a> Bits<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Bits { data, pos, buf: 0, nbits: 0, real: 0, end: None, overrun: false }
    }

    /// Load bytes until at least 57 bits are buffered.
    #[inline]
    fn fill(&mut self) {
        while self.nbits <= 56 {
            let byte = match self.data.get(self.pos) {
                Some(&b) if b != 0xFF && self.end.is_none() => {
                    self.pos += 1;
                    self.real += 8;
                    b
                }
                _ => self.special_byte(),
            };
            self.buf |= (byte as u64) << (56 - self.nbits);
            self.nbits += 8;
        }
    }

    /// The next byte where it is not plain data: FF 00 is a data FF, FF FF … are fill bytes,
    /// FF xx is a marker; at a marker or the end of the file, zero padding.
    #[cold]
    fn special_byte(&mut self) -> u8 {
        if self.end.is_some() {
            return 0;
        }
        if self.pos >= self.data.len() {
            self.end = Some(End::Eof);
            return 0;
        }
        let mut q = self.pos + 1;
        while self.data.get(q) == Some(&0xFF) {
            q += 1;
        }
        match self.data.get(q) {
            Some(0) => {
                self.pos = q + 1;
                self.real += 8;
                0xFF
            }
            Some(_) => {
                self.end = Some(End::Marker);
                0
            }
            None => {
                self.end = Some(End::Eof);
                0
            }
        }
    }

    #[inline]
    fn consume(&mut self, n: u32) {
        self.buf <<= n;
        self.nbits -= n;
        if n > self.real {
            self.overrun = true;
            self.real = 0;
        } else {
            self.real -= n;
        }
    }

    /// The next `n` (1..=16) bits as an unsigned value.
    #[inline]
    fn bits(&mut self, n: u32) -> u32 {
        if self.nbits < n {
            self.fill();
        }
        let v = (self.buf >> (64 - n)) as u32;
        self.consume(n);
        v
    }

    /// `n` bits (0..=16) as a signed coefficient value (JPEG's EXTEND).
    #[inline]
    fn receive_extend(&mut self, n: u32) -> i32 {
        if n == 0 {
            return 0;
        }
        let v = self.bits(n) as i32;
        if v < 1 << (n - 1) {
            v - (1 << n) + 1
        } else {
            v
        }
    }

    /// The next Huffman-coded symbol. A bit pattern that matches no code (corrupt data) reads as
    /// symbol 0 after 17 bits, as in libjpeg (which warns and goes on).
    #[inline]
    fn decode(&mut self, t: &Huffman) -> u8 {
        if self.nbits < 17 {
            self.fill();
        }
        let e = t.lookup[(self.buf >> (64 - LOOKUP_BITS)) as usize];
        if e != 0 {
            self.consume((e >> 8) as u32);
            return e as u8;
        }
        let mut l = LOOKUP_BITS as usize + 1;
        let mut code = (self.buf >> (64 - l)) as i32;
        while code > t.maxcode[l] {
            l += 1;
            if l > 16 {
                self.consume(17);
                return 0;
            }
            code = (self.buf >> (64 - l)) as i32;
        }
        self.consume(l as u32);
        t.symbols[((code + t.valoffset[l]) & 0xFF) as usize]
    }
}

// ---------------------------------------------------------------------------------------------
// Inverse DCT: jpeg_idct_islow, as libjpeg-turbo's SSE2/AVX2 code computes it.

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
fn idct_islow(coef: &[i16; 64], quant: &[i16; 64], out: &mut [u8], stride: usize) {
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

// ---------------------------------------------------------------------------------------------
// Colour conversion (jdcolor.c's ycc_rgb_convert and build_ycc_rgb_table).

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

// ---------------------------------------------------------------------------------------------
// The frame and its components.

struct Component {
    id: u8,
    h: usize,
    v: usize,
    tq: usize,
    /// Quantization table (natural order), latched when the component's scan starts.
    quant: Option<[i16; 64]>,
    /// Samples at the component's resolution, padded to whole MCUs.
    plane: Vec<u8>,
    stride: usize,
    /// The component's real size: ceil(width · h / hmax) × ceil(height · v / vmax).
    dw: usize,
    dh: usize,
    scanned: bool,
    /// Progressive files: the coefficients of every block (natural order, 64 per block, blocks
    /// row by row over the padded plane), and per zigzag position the last Al it was coded
    /// with (-1: never), as libjpeg's coef_bits.
    coefs: Vec<i16>,
    coef_bits: [i32; 64],
}

struct Frame {
    width: usize,
    height: usize,
    comps: Vec<Component>,
    hmax: usize,
    vmax: usize,
    mcux: usize,
    mcuy: usize,
    allocated: bool,
    progressive: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum ScanKind {
    Sequential,
    DcFirst,
    DcRefine,
    AcFirst,
    AcRefine,
}

/// A vector of `n` copies of `v`, or TooLarge where the allocation fails.
fn try_filled<T: Clone>(n: usize, v: T) -> Result<Vec<T>> {
    let mut out = Vec::new();
    if out.try_reserve_exact(n).is_err() {
        return Err(JpegError::TooLarge(format!("cannot allocate {n} samples")));
    }
    out.resize(n, v);
    Ok(out)
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum ColorSpace {
    Gray,
    YCbCr,
    Rgb,
}

struct Decoder<'a> {
    data: &'a [u8],
    limits: Limits,
    qtables: [Option<[u16; 64]>; 4],
    dc_specs: [Option<HuffSpec>; 4],
    ac_specs: [Option<HuffSpec>; 4],
    restart_interval: usize,
    saw_jfif: bool,
    adobe_transform: Option<u8>,
    frame: Option<Frame>,
    color: Option<ColorSpace>,
    scans: usize,
}

fn be16(b: &[u8], at: usize) -> usize {
    ((b[at] as usize) << 8) | b[at + 1] as usize
}

impl<'a> Decoder<'a> {
    fn new(data: &'a [u8], limits: Limits) -> Self {
        Decoder {
            data,
            limits,
            qtables: [None; 4],
            dc_specs: [None, None, None, None],
            ac_specs: [None, None, None, None],
            restart_interval: 0,
            saw_jfif: false,
            adobe_transform: None,
            frame: None,
            color: None,
            scans: 0,
        }
    }

    /// The next marker at or after `p`, skipping stray bytes and FF fill bytes as libjpeg does:
    /// (marker code, position just after it), or None at the end of the file.
    fn next_marker(&self, mut p: usize) -> Option<(u8, usize)> {
        let d = self.data;
        loop {
            while p < d.len() && d[p] != 0xFF {
                p += 1;
            }
            while p < d.len() && d[p] == 0xFF {
                p += 1;
            }
            match d.get(p) {
                None => return None,
                Some(0) => p += 1, // a stuffed FF 00 outside a scan: skip it
                Some(&m) => return Some((m, p + 1)),
            }
        }
    }

    /// The bytes `at..at + n`, or None past the end of the file.
    fn bytes(&self, at: usize, n: usize) -> Option<&'a [u8]> {
        self.data.get(at..at.checked_add(n)?)
    }

    /// The declared length of the segment whose length field is at `at`.
    fn length(&self, at: usize) -> Option<usize> {
        self.bytes(at, 2).map(|b| be16(b, 0))
    }

    fn run(mut self) -> Result<Decoded> {
        let d = self.data;
        if !is_jpeg(d) {
            return invalid("no SOI marker (not a JPEG file)");
        }
        if d.get(2) != Some(&0xFF) {
            // Pillow identifies JPEG files by FF D8 FF and does not open anything else.
            return invalid("SOI is not followed by a marker");
        }
        // Once a single scan has covered every component the image is complete: libjpeg, as
        // Pillow drives it, has delivered every row, and reads on only to find EOI. Its errors
        // there still fail the decode; running out of data (a segment past the end of the file,
        // no EOI) does not. Before that point every truncation is an error.
        let mut complete = false;
        let mut p = 2;
        loop {
            let Some((m, at)) = self.next_marker(p) else {
                if complete {
                    break;
                }
                return invalid("truncated (the file ends before its EOI marker)");
            };
            // Each arm gives the position after the marker's segment, or None where the file
            // ends inside it.
            let next: Option<usize> = match m {
                0xC0..=0xC3 | 0xC5..=0xCB | 0xCD..=0xCF if self.frame.is_some() => {
                    return invalid("a second frame header (SOF)")
                }
                0xC0..=0xC2 => match self.length(at).and_then(|n| self.bytes(at + 2, n.saturating_sub(2))) {
                    Some(seg) => {
                        self.read_sof(seg, m == 0xC2)?;
                        Some(at + 2 + seg.len())
                    }
                    None => None,
                },
                0xC3 => return unsupported("lossless (SOF3)"),
                0xC5..=0xC7 | 0xCD..=0xCF => return unsupported(format!("hierarchical (SOF{})", m - 0xC0)),
                0xC9..=0xCB => return unsupported(format!("arithmetic coding (SOF{})", m - 0xC0)),
                0xC8 => return unsupported("SOF marker JPG (reserved for extensions)"),
                0xC4 => self.read_dht(at)?,
                0xDB => self.read_dqt(at)?,
                0xCC => self.read_dac(at)?,
                0xDD => match self.length(at) {
                    Some(4) => self.bytes(at + 2, 2).map(|v| {
                        self.restart_interval = be16(v, 0);
                        at + 4
                    }),
                    Some(n) => return invalid(format!("bad DRI segment length {n}")),
                    None => None,
                },
                0xE0..=0xEF | 0xFE | 0xDC => {
                    // APPn, COM, DNL: skipped; APP0 (JFIF) and APP14 (Adobe) inform the colour space.
                    match self.length(at) {
                        Some(n) if n < 2 && !complete => return invalid(format!("bad segment length {n}")),
                        Some(n) if n < 2 => Some(at + 2), // libjpeg skips nothing
                        Some(n) => {
                            let seg = &d[(at + 2).min(d.len())..(at + n).min(d.len())];
                            if m == 0xE0 && seg.len() >= 14 && seg.starts_with(b"JFIF\0") {
                                self.saw_jfif = true;
                            }
                            if m == 0xEE && seg.len() >= 12 && seg.starts_with(b"Adobe") {
                                self.adobe_transform = Some(seg[11]);
                            }
                            (at + n <= d.len()).then_some(at + n)
                        }
                        None => None,
                    }
                }
                0xDA if complete => {
                    self.check_sos(at)?;
                    None
                }
                0xDA => match self.length(at).and_then(|n| self.bytes(at + 2, n.saturating_sub(2))) {
                    Some(seg) => {
                        let first = self.scans == 0;
                        let p = self.read_scan(seg, at + 2 + seg.len())?;
                        complete = first
                            && self.frame.as_ref().is_some_and(|f| !f.progressive && f.comps.len() == seg[0] as usize);
                        Some(p)
                    }
                    None => None,
                },
                0xD9 => break,
                0xD0..=0xD7 | 0x01 => Some(at), // stray RSTn / TEM: no payload, ignored
                0xD8 => return invalid("a second SOI marker"),
                _ => return invalid(format!("unknown marker 0x{m:02X}")),
            };
            match next {
                Some(n) => p = n,
                None if complete => break,
                None => return invalid(format!("truncated (the file ends inside the marker 0x{m:02X} segment)")),
            }
        }
        if self.frame.is_none() {
            return invalid("no frame header (SOF) before EOI");
        }
        if self.scans == 0 {
            return invalid("no image data (no scan before EOI)");
        }
        self.output()
    }

    /// DQT at `at`, read as libjpeg's get_dqt does: each table takes 64 or 128 bytes whatever
    /// the declared length, which must come out exact.
    fn read_dqt(&mut self, at: usize) -> Result<Option<usize>> {
        let Some(len) = self.length(at) else { return Ok(None) };
        let mut left = len as i64 - 2;
        let mut q = at + 2;
        while left > 0 {
            let Some(&[b]) = self.bytes(q, 1) else { return Ok(None) };
            let (prec, slot) = (b >> 4, (b & 15) as usize);
            if slot >= 4 {
                return invalid(format!("DQT defines table {slot} (at most 4 tables)"));
            }
            let n = if prec == 0 { 64 } else { 128 };
            let Some(v) = self.bytes(q + 1, n) else { return Ok(None) };
            let mut t = [0u16; 64];
            for (k, &pos) in NATURAL.iter().enumerate() {
                t[pos] = if prec == 0 { v[k] as u16 } else { be16(v, 2 * k) as u16 };
            }
            self.qtables[slot] = Some(t);
            q += 1 + n;
            left -= 1 + n as i64;
        }
        if left != 0 {
            return invalid("bad DQT segment length");
        }
        Ok(Some(q))
    }

    /// DHT at `at`, read as libjpeg's get_dht does (the codes themselves are checked when a scan
    /// uses the table).
    fn read_dht(&mut self, at: usize) -> Result<Option<usize>> {
        let Some(len) = self.length(at) else { return Ok(None) };
        let mut left = len as i64 - 2;
        let mut q = at + 2;
        while left > 16 {
            let Some(h) = self.bytes(q, 17) else { return Ok(None) };
            let index = h[0];
            let mut counts = [0u8; 16];
            counts.copy_from_slice(&h[1..17]);
            let total: usize = counts.iter().map(|&c| c as usize).sum();
            left -= 17;
            if total > 256 || total as i64 > left {
                return invalid("bad Huffman table (code counts)");
            }
            let Some(symbols) = self.bytes(q + 17, total) else { return Ok(None) };
            let (ac, slot) = (index & 0x10 != 0, (index & !0x10) as usize);
            if slot >= 4 {
                return invalid(format!("DHT defines table 0x{index:02X} (at most 4 of each kind)"));
            }
            let spec = HuffSpec { counts, symbols: symbols.to_vec() };
            if ac {
                self.ac_specs[slot] = Some(spec);
            } else {
                self.dc_specs[slot] = Some(spec);
            }
            q += 17 + total;
            left -= total as i64;
        }
        if left != 0 {
            return invalid("bad DHT segment length");
        }
        Ok(Some(q))
    }

    /// DAC (arithmetic-coding conditioning) at `at`: not used by Huffman files, but checked as
    /// libjpeg's get_dac does.
    fn read_dac(&mut self, at: usize) -> Result<Option<usize>> {
        let Some(len) = self.length(at) else { return Ok(None) };
        let mut left = len as i64 - 2;
        let mut q = at + 2;
        while left > 0 {
            let Some(&[index, val]) = self.bytes(q, 2) else { return Ok(None) };
            left -= 2;
            q += 2;
            if index >= 32 || (index < 16 && (val & 15) > (val >> 4)) {
                return invalid("bad DAC segment");
            }
        }
        if left != 0 {
            return invalid("bad DAC segment length");
        }
        Ok(Some(q))
    }

    /// A scan header after the image is complete: libjpeg expects EOI there and fails, once it
    /// has read the header (a header cut off by the end of the file is not an error).
    fn check_sos(&self, at: usize) -> Result<()> {
        let (Some(len), Some(&[n])) = (self.length(at), self.bytes(at + 2, 1)) else { return Ok(()) };
        let n = n as usize;
        if len != 2 * n + 6 || n == 0 || n > 4 {
            return invalid("bad scan header (SOS)");
        }
        let frame = self.frame.as_ref().expect("complete implies a frame");
        let mut seen: Vec<usize> = Vec::with_capacity(n);
        for k in 0..n {
            let Some(&[id, _]) = self.bytes(at + 3 + 2 * k, 2) else { return Ok(()) };
            match (0..frame.comps.len()).find(|&ci| frame.comps[ci].id == id && !seen.contains(&ci)) {
                Some(ci) => seen.push(ci),
                None => return invalid(format!("scan names component id {id}, which is not in the frame (or twice)")),
            }
        }
        if self.bytes(at + 3 + 2 * n, 3).is_none() {
            return Ok(());
        }
        invalid("a second scan in a single-scan image (EOI expected)")
    }

    fn read_sof(&mut self, seg: &[u8], progressive: bool) -> Result<()> {
        if self.frame.is_some() {
            return invalid("two frame headers (SOF)");
        }
        if seg.len() < 6 {
            return invalid("truncated frame header (SOF)");
        }
        let precision = seg[0];
        let height = be16(seg, 1);
        let width = be16(seg, 3);
        let n = seg[5] as usize;
        if precision != 8 {
            return unsupported(format!("{precision}-bit samples"));
        }
        if n == 4 {
            return unsupported("4 components (CMYK or YCCK)");
        }
        if n != 1 && n != 3 {
            return invalid(format!("{n} components (1 or 3 expected)"));
        }
        if seg.len() != 6 + 3 * n {
            return invalid("bad frame header (SOF) length");
        }
        if width == 0 || height == 0 {
            return invalid(format!("empty image ({width}×{height}; a height defined later by DNL is not supported)"));
        }
        let mut comps = Vec::with_capacity(n);
        for c in seg[6..].chunks_exact(3) {
            let (h, v) = ((c[1] >> 4) as usize, (c[1] & 15) as usize);
            if !(1..=4).contains(&h) || !(1..=4).contains(&v) {
                return invalid(format!("bad sampling factors {h}×{v}"));
            }
            if c[2] >= 4 {
                return invalid(format!("quantization table {} (at most 4 tables)", c[2]));
            }
            comps.push(Component {
                id: c[0],
                h,
                v,
                tq: c[2] as usize,
                quant: None,
                plane: Vec::new(),
                stride: 0,
                dw: 0,
                dh: 0,
                scanned: false,
                coefs: Vec::new(),
                coef_bits: [-1; 64],
            });
        }
        if comps.iter().any(|c| c.h > 2 || c.v > 2) {
            return unsupported("sampling factors 3 or 4");
        }
        let max_side = self.limits.max_side as usize;
        if width > max_side || height > max_side {
            return Err(JpegError::TooLarge(format!(
                "{width}×{height} pixels, at most {} a side",
                self.limits.max_side
            )));
        }
        let hmax = comps.iter().map(|c| c.h).max().unwrap_or(1);
        let vmax = comps.iter().map(|c| c.v).max().unwrap_or(1);
        let mcux = width.div_ceil(8 * hmax);
        let mcuy = height.div_ceil(8 * vmax);
        let mut total = (width * height * 3) as u64;
        for c in &mut comps {
            c.stride = mcux * c.h * 8;
            c.dw = (width * c.h).div_ceil(hmax);
            c.dh = (height * c.v).div_ceil(vmax);
            // The plane, and for a progressive file its 16-bit coefficients as well.
            total += (c.stride * mcuy * c.v * 8) as u64 * if progressive { 3 } else { 1 };
        }
        if total > self.limits.max_bytes {
            return Err(JpegError::TooLarge(format!(
                "{width}×{height} pixels need {total} bytes to decode, at most {} allowed",
                self.limits.max_bytes
            )));
        }
        self.frame = Some(Frame { width, height, comps, hmax, vmax, mcux, mcuy, allocated: false, progressive });
        Ok(())
    }

    /// Decode one scan whose header is `seg`; its entropy-coded data starts at `start`. Returns
    /// where the marker search goes on.
    fn read_scan(&mut self, seg: &[u8], start: usize) -> Result<usize> {
        let Some(mut frame) = self.frame.take() else {
            return invalid("scan (SOS) before the frame header (SOF)");
        };
        let next = self.decode_scan(&mut frame, seg, start);
        self.frame = Some(frame);
        next
    }

    fn decode_scan(&mut self, frame: &mut Frame, seg: &[u8], start: usize) -> Result<usize> {
        let n = seg.first().copied().unwrap_or(0) as usize;
        if n == 0 || n > 4 || seg.len() != 1 + 2 * n + 3 {
            return invalid("bad scan header (SOS)");
        }
        // The colour space is libjpeg's guess once the header is complete (at the first SOS).
        if self.color.is_none() {
            self.color = Some(if frame.comps.len() == 1 {
                ColorSpace::Gray
            } else if self.saw_jfif {
                ColorSpace::YCbCr
            } else if let Some(t) = self.adobe_transform {
                if t == 0 {
                    ColorSpace::Rgb
                } else {
                    ColorSpace::YCbCr
                }
            } else if frame.comps.iter().map(|c| c.id).eq(*b"RGB") {
                ColorSpace::Rgb
            } else {
                ColorSpace::YCbCr
            });
        }
        // Scan members: (component, DC table slot, AC table slot). As in libjpeg, an id matches
        // the first frame component with that id not already in this scan.
        let mut members: Vec<(usize, usize, usize)> = Vec::with_capacity(n);
        for k in 0..n {
            let (id, tables) = (seg[1 + 2 * k], seg[2 + 2 * k]);
            let Some(ci) =
                (0..frame.comps.len()).find(|&ci| frame.comps[ci].id == id && !members.iter().any(|m| m.0 == ci))
            else {
                return invalid(format!("scan names component id {id}, which is not in the frame (or twice)"));
            };
            members.push((ci, (tables >> 4) as usize, (tables & 15) as usize));
        }
        let tail = &seg[1 + 2 * n..];
        let (ss, se, ah, al) = (tail[0] as usize, tail[1] as usize, (tail[2] >> 4) as u32, (tail[2] & 15) as u32);
        let kind = if frame.progressive {
            // jdphuff.c's checks of the scan parameters (errors), then its progression record
            // (inconsistencies there are only warnings).
            let dc = ss == 0;
            let bad = if dc { se != 0 } else { ss > se || se > 63 || n != 1 } || (ah != 0 && al + 1 != ah) || al > 13;
            if bad {
                return invalid(format!("bad progressive scan (Ss={ss}, Se={se}, Ah={ah}, Al={al})"));
            }
            for &(ci, _, _) in &members {
                for bits in &mut frame.comps[ci].coef_bits[ss..=se] {
                    *bits = al as i32;
                }
            }
            match (dc, ah) {
                (true, 0) => ScanKind::DcFirst,
                (true, _) => ScanKind::DcRefine,
                (false, 0) => ScanKind::AcFirst,
                (false, _) => ScanKind::AcRefine,
            }
        } else {
            ScanKind::Sequential
        };
        // Tables in use: quantization (latched the first time a component is scanned) and Huffman
        // (only those the scan's kind reads; sequential scans fall back to the standard tables).
        let mut dc_tabs = Vec::with_capacity(n);
        let mut ac_tabs = Vec::with_capacity(n);
        for &(ci, dc, ac) in &members {
            let comp = &mut frame.comps[ci];
            if comp.scanned && kind == ScanKind::Sequential {
                return invalid(format!("component id {} appears in two scans", comp.id));
            }
            if comp.quant.is_none() {
                let Some(q) = self.qtables[comp.tq] else {
                    return invalid(format!("quantization table {} is not defined", comp.tq));
                };
                // libjpeg-turbo keeps the multipliers as 16-bit integers.
                comp.quant = Some(q.map(|v| v as i16));
            }
            let sequential = kind == ScanKind::Sequential;
            if matches!(kind, ScanKind::Sequential | ScanKind::DcFirst) {
                dc_tabs.push(Huffman::build(&huff_spec(&self.dc_specs, dc, false, sequential)?, true)?);
            }
            if matches!(kind, ScanKind::Sequential | ScanKind::AcFirst | ScanKind::AcRefine) {
                ac_tabs.push(Huffman::build(&huff_spec(&self.ac_specs, ac, true, sequential)?, false)?);
            }
        }
        let single = n == 1;
        let (units, blocks_wide) = if single {
            let c = &frame.comps[members[0].0];
            (c.dw.div_ceil(8) * c.dh.div_ceil(8), c.dw.div_ceil(8))
        } else {
            let blocks: usize = members.iter().map(|m| frame.comps[m.0].h * frame.comps[m.0].v).sum();
            if blocks > MAX_BLOCKS_IN_MCU {
                return invalid(format!(
                    "sampling factors too large for an interleaved scan ({blocks} blocks per MCU, at most \
                     {MAX_BLOCKS_IN_MCU})"
                ));
            }
            (frame.mcux * frame.mcuy, frame.mcux)
        };
        if !frame.allocated {
            for c in &mut frame.comps {
                let size = c.stride * frame.mcuy * c.v * 8;
                // A component no scan covers decodes as all-zero coefficients: mid-gray.
                c.plane = try_filled(size, 128u8)?;
                if frame.progressive {
                    c.coefs = try_filled(size, 0i16)?;
                }
            }
            frame.allocated = true;
        }

        let restart = self.restart_interval;
        let mut bits = Bits::new(self.data, start);
        let mut preds = [0i32; 4];
        let mut eobrun = 0u32;
        // libjpeg's "insufficient data": once a segment has run out, its remaining MCUs are left
        // alone (all-zero coefficient blocks, flat 128, in a sequential scan) until the next restart.
        let mut insufficient = false;
        let mut next_rst = 0u8;
        let mut coef = [0i16; 64];
        for u in 0..units {
            if restart > 0 && u > 0 && u % restart == 0 {
                let (b, reset) = self.restart(&bits, next_rst)?;
                bits = b;
                if reset {
                    insufficient = false;
                }
                next_rst = (next_rst + 1) & 7;
                preds = [0; 4];
                eobrun = 0;
            }
            let (mx, my) = (u % blocks_wide, u / blocks_wide);
            for (k, &(ci, _, _)) in members.iter().enumerate() {
                let comp = &mut frame.comps[ci];
                let (h, v) = if single { (1, 1) } else { (comp.h, comp.v) };
                let stride = comp.stride;
                for by in 0..v {
                    for bx in 0..h {
                        let (row, col) = (my * v + by, mx * h + bx);
                        if kind == ScanKind::Sequential {
                            let offset = row * 8 * stride + col * 8;
                            let out = &mut comp.plane[offset..];
                            if insufficient {
                                for r in 0..8 {
                                    out[r * stride..r * stride + 8].fill(128);
                                }
                                continue;
                            }
                            coef.fill(0);
                            decode_block(&mut bits, &dc_tabs[k], &ac_tabs[k], &mut preds[k], &mut coef);
                            idct_islow(&coef, comp.quant.as_ref().expect("latched above"), out, stride);
                            continue;
                        }
                        // Progressive: refine the stored coefficients. Only DC refinement reads on
                        // when the data ran out (zero bits change nothing there).
                        if insufficient && kind != ScanKind::DcRefine {
                            continue;
                        }
                        let at = (row * (stride / 8) + col) * 64;
                        let block: &mut [i16; 64] = (&mut comp.coefs[at..at + 64]).try_into().expect("64");
                        match kind {
                            ScanKind::DcFirst => {
                                let s = bits.decode(&dc_tabs[k]) as u32;
                                let diff = bits.receive_extend(s);
                                let Some(dc) = preds[k].checked_add(diff) else {
                                    return invalid("DC coefficient out of range");
                                };
                                preds[k] = dc;
                                block[0] = dc.wrapping_shl(al) as i16;
                            }
                            ScanKind::DcRefine => {
                                if bits.bits(1) != 0 {
                                    block[0] |= (1i32 << al) as i16;
                                }
                            }
                            ScanKind::AcFirst => ac_first(&mut bits, &ac_tabs[0], block, ss, se, al, &mut eobrun),
                            ScanKind::AcRefine => ac_refine(&mut bits, &ac_tabs[0], block, ss, se, al, &mut eobrun),
                            ScanKind::Sequential => unreachable!(),
                        }
                    }
                }
            }
            if bits.overrun && !insufficient {
                if bits.end == Some(End::Eof) {
                    return invalid("truncated (the file ends inside the image data)");
                }
                insufficient = true;
            }
        }
        if bits.end == Some(End::Eof) {
            // libjpeg reads ahead for its bit buffer and would be left waiting for more data.
            return invalid("truncated (the file ends inside the image data)");
        }
        for &(ci, _, _) in &members {
            frame.comps[ci].scanned = true;
        }
        self.scans += 1;
        Ok(bits.pos)
    }

    /// Process a restart point (libjpeg's process_restart and read_restart_marker, with
    /// jpeg_resync_to_restart's choices when the marker found is not the expected RSTn). Returns
    /// the bit reader to go on with and whether the out-of-data state is cleared.
    fn restart(&self, bits: &Bits<'a>, expected: u8) -> Result<(Bits<'a>, bool)> {
        let rst = |n: u8| 0xD0 + (n & 7);
        let mut pos = bits.pos;
        loop {
            let Some((m, after)) = self.next_marker(pos) else {
                return invalid("truncated (the file ends inside the image data)");
            };
            let before = after - 2;
            if m == rst(expected) {
                return Ok((Bits::new(self.data, after), true));
            }
            if m < 0xC0 {
                pos = after; // not a valid marker: skip it and look further
            } else if !(0xD0..=0xD7).contains(&m) || m == rst(expected + 1) || m == rst(expected + 2) {
                // A marker that ends the scan, or a later restart: leave it in place; the rest
                // of this interval reads as zero bits.
                let mut b = Bits::new(self.data, before);
                b.end = Some(End::Marker);
                return Ok((b, false));
            } else if m == rst(expected.wrapping_sub(1)) || m == rst(expected.wrapping_sub(2)) {
                pos = after; // an earlier restart: skip it
            } else {
                return Ok((Bits::new(self.data, after), true)); // taken as the expected one
            }
        }
    }

    fn output(self) -> Result<Decoded> {
        let mut frame = self.frame.expect("checked by the caller");
        if frame.progressive {
            if needs_block_smoothing(&frame) {
                return unsupported(
                    "progressive JPEG whose first AC coefficients are not fully refined (libjpeg would apply block \
                     smoothing)",
                );
            }
            for c in &mut frame.comps {
                let Some(q) = c.quant else { continue }; // never scanned: stays mid-gray
                let bw = c.stride / 8;
                for (b, coefs) in c.coefs.chunks_exact(64).enumerate() {
                    let offset = (b / bw) * 8 * c.stride + (b % bw) * 8;
                    idct_islow(coefs.try_into().expect("64"), &q, &mut c.plane[offset..], c.stride);
                }
            }
        }
        let color = self.color.unwrap_or(ColorSpace::YCbCr);
        let (w, h) = (frame.width, frame.height);
        let mut rgb = Vec::new();
        if rgb.try_reserve_exact(w * h * 3).is_err() {
            return Err(JpegError::TooLarge(format!("cannot allocate {} bytes", w * h * 3)));
        }
        rgb.resize(w * h * 3, 0);
        let ups: Vec<Upsampler> = frame.comps.iter().map(|c| Upsampler::new(c, frame.hmax, frame.vmax)).collect();
        let widest = frame.comps.iter().map(|c| c.dw).max().unwrap_or(0);
        let mut scratch: Vec<Vec<u8>> = ups.iter().map(|_| vec![0u8; w + 2 * widest]).collect();
        let mut colsum = vec![0i32; widest];
        let mut planar = vec![0u8; 3 * w];
        for y in 0..h {
            let mut rows: [&[u8]; 3] = [&[], &[], &[]];
            for ((c, u), (row, buf)) in frame.comps.iter().zip(&ups).zip(rows.iter_mut().zip(scratch.iter_mut())) {
                *row = u.row(c, y, w, buf, &mut colsum);
            }
            let out = &mut rgb[y * w * 3..(y + 1) * w * 3];
            match color {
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
                ColorSpace::YCbCr => ycc_to_rgb_row(rows[0], rows[1], rows[2], out, &mut planar),
            }
        }
        Ok(Decoded { width: w, height: h, rgb })
    }
}

/// Whether libjpeg would decode this (fully read) progressive image with block smoothing
/// (jdcoefct.c's smoothing_ok, do_block_smoothing being on by default): every component has a
/// quantization table whose DC and first nine AC entries are nonzero and has had a DC scan, and
/// some component's AC coefficients 1..=9 (zigzag) did not end at full precision.
fn needs_block_smoothing(frame: &Frame) -> bool {
    let mut useful = false;
    for c in &frame.comps {
        let Some(q) = &c.quant else { return false };
        if NATURAL[..10].iter().any(|&pos| q[pos] == 0) || c.coef_bits[0] < 0 {
            return false;
        }
        useful |= c.coef_bits[1..10].iter().any(|&b| b != 0);
    }
    useful
}

/// The table in `slot`, or for a sequential scan libjpeg's standard one where slot 0 or 1 was
/// never defined (its progressive decoder has no such default).
fn huff_spec(specs: &[Option<HuffSpec>; 4], slot: usize, ac: bool, sequential: bool) -> Result<HuffSpec> {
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

/// Decode one block's coefficients (natural order) as libjpeg's decode_mcu does.
#[inline]
fn decode_block(bits: &mut Bits, dc: &Huffman, ac: &Huffman, pred: &mut i32, coef: &mut [i16; 64]) {
    let s = bits.decode(dc) as u32;
    let diff = bits.receive_extend(s);
    *pred = pred.wrapping_add(diff);
    coef[0] = *pred as i16;
    let mut k = 1usize;
    while k < 64 {
        let rs = bits.decode(ac);
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s != 0 {
            k += r;
            let v = bits.receive_extend(s);
            // A run past the end lands on the last coefficient, as in libjpeg (whose zigzag
            // table has 16 extra entries pointing there).
            coef[natural(k)] = v as i16;
        } else if r == 15 {
            k += 15;
        } else {
            break;
        }
        k += 1;
    }
}

/// Zigzag position → natural position, with libjpeg's extra entries past the end (a corrupt run
/// can go beyond 63; libjpeg's table sends those to 63).
#[inline]
fn natural(k: usize) -> usize {
    if k < 64 {
        NATURAL[k]
    } else {
        63
    }
}

/// A first AC scan of one block (jdphuff.c's decode_mcu_AC_first): band ss..=se at point
/// transform `al`, with end-of-band runs across blocks.
fn ac_first(bits: &mut Bits, t: &Huffman, block: &mut [i16; 64], ss: usize, se: usize, al: u32, eobrun: &mut u32) {
    if *eobrun > 0 {
        *eobrun -= 1;
        return;
    }
    let mut k = ss;
    while k <= se {
        let rs = bits.decode(t);
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s != 0 {
            k += r;
            let v = bits.receive_extend(s);
            block[natural(k)] = v.wrapping_shl(al) as i16;
        } else if r == 15 {
            k += 15;
        } else {
            *eobrun = 1 << r;
            if r != 0 {
                *eobrun += bits.bits(r as u32);
            }
            *eobrun -= 1;
            break;
        }
        k += 1;
    }
}

/// An AC refinement scan of one block (jdphuff.c's decode_mcu_AC_refine): one more bit of
/// precision for the band's nonzero coefficients, and newly nonzero ones of magnitude 1 << al.
fn ac_refine(bits: &mut Bits, t: &Huffman, block: &mut [i16; 64], ss: usize, se: usize, al: u32, eobrun: &mut u32) {
    let p1 = (1i32 << al) as i16;
    let m1 = (-1i32 << al) as i16;
    // A correction bit for an already nonzero coefficient: 1 if its magnitude grows by p1.
    let correct = |bits: &mut Bits, c: &mut i16| {
        if bits.bits(1) != 0 && *c & p1 == 0 {
            *c = if *c >= 0 { c.wrapping_add(p1) } else { c.wrapping_add(m1) };
        }
    };
    let mut k = ss;
    if *eobrun == 0 {
        while k <= se {
            let rs = bits.decode(t);
            let (mut r, s) = ((rs >> 4) as i32, rs & 15);
            let mut new = 0i16;
            if s != 0 {
                // (A size other than 1 is corrupt; libjpeg warns and reads it as 1.)
                new = if bits.bits(1) != 0 { p1 } else { m1 };
            } else if r != 15 {
                *eobrun = 1 << r;
                if r != 0 {
                    *eobrun += bits.bits(r as u32);
                }
                break;
            }
            // Skip r zero coefficients (refining the nonzero ones passed) to the new one's place.
            loop {
                let pos = NATURAL[k];
                if block[pos] != 0 {
                    correct(bits, &mut block[pos]);
                } else {
                    r -= 1;
                    if r < 0 {
                        break;
                    }
                }
                k += 1;
                if k > se {
                    break;
                }
            }
            if s != 0 {
                block[natural(k)] = new;
            }
            k += 1;
        }
    }
    if *eobrun > 0 {
        // The rest of the band is in an end-of-band run: only corrections.
        while k <= se {
            let pos = NATURAL[k];
            if block[pos] != 0 {
                correct(bits, &mut block[pos]);
            }
            k += 1;
        }
        *eobrun -= 1;
    }
}

// ---------------------------------------------------------------------------------------------
// Upsampling (jdsample.c with fancy upsampling).

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Upsampler {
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
    fn new(c: &Component, hmax: usize, vmax: usize) -> Self {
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
    fn row<'s>(&self, c: &'s Component, y: usize, w: usize, scratch: &'s mut [u8], colsum: &mut [i32]) -> &'s [u8] {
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
