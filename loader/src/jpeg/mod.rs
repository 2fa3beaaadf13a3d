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
//!
//! # Layout
//!
//! This file holds the public API and the driver: the marker segments (tables, frame and scan
//! headers) read in file order, then the output stage. The stages it drives are in their own
//! files, each depending only on the ones below it: `scan.rs` (entropy-coded scans) on `bits.rs`
//! (markers and the bit reader), `huffman.rs`, `idct.rs` and `frame.rs` (the frame's planes and
//! coefficients); `upsample.rs` and `color.rs` for the output; `zigzag.rs` and `error.rs` at the
//! bottom.

mod bits;
mod color;
mod error;
mod frame;
mod huffman;
mod idct;
mod scan;
mod upsample;
mod zigzag;

pub use error::JpegError;

use crate::limits::{MAX_JPEG_BLOCK_VISITS_PER_BLOCK, MAX_JPEG_SCANS};
use bits::next_marker;
use color::ColorSpace;
use error::{invalid, unsupported, Result};
use frame::{needs_block_smoothing, Component, Frame};
use huffman::HuffSpec;
use idct::idct_islow;
use scan::{decode_scan, ScanContext};
use upsample::Upsampler;
use zigzag::NATURAL;

/// Bounds checked against the frame header before any pixel memory is allocated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// The largest width and height accepted.
    pub max_side: u32,
    /// The most pixels accepted (width × height), checked from the frame header.
    pub max_pixels: u64,
    /// The most bytes the decoder may allocate for sample planes and the RGB output together.
    pub max_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_side: 16384, max_pixels: 1 << 28, max_bytes: 1 << 30 }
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
            let Some((m, at)) = next_marker(d, p) else {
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
        if width > max_side || height > max_side || (width * height) as u64 > self.limits.max_pixels {
            return Err(JpegError::TooLarge(format!(
                "{width}×{height} pixels, at most {} a side and {} in all",
                self.limits.max_side, self.limits.max_pixels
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
        self.frame =
            Some(Frame { width, height, comps, hmax, vmax, mcux, mcuy, allocated: false, progressive, visits: 0 });
        Ok(())
    }

    /// Decode one scan whose header is `seg`; its entropy-coded data starts at `start`. Returns
    /// where the marker search goes on.
    fn read_scan(&mut self, seg: &[u8], start: usize) -> Result<usize> {
        let Some(mut frame) = self.frame.take() else {
            return invalid("scan (SOS) before the frame header (SOF)");
        };
        // Bounded work: at most MAX_JPEG_SCANS scans, and at most MAX_JPEG_BLOCK_VISITS_PER_BLOCK
        // block decodes per block of the frame over all of them (a few bytes of end-of-band runs
        // can sweep a large frame once per scan).
        if self.scans >= MAX_JPEG_SCANS {
            return invalid(format!(
                "more than {MAX_JPEG_SCANS} scans (libjpeg-turbo's own fuzzers stop at 500; encoders write about 10)"
            ));
        }
        if frame.visits > MAX_JPEG_BLOCK_VISITS_PER_BLOCK * frame.blocks() {
            return invalid(format!(
                "its scans decode every block more than {MAX_JPEG_BLOCK_VISITS_PER_BLOCK} times over \
                 (encoders need about 6)"
            ));
        }
        // The colour space is libjpeg's guess once the header is complete (at the first SOS).
        if self.color.is_none() {
            let ids: Vec<u8> = frame.comps.iter().map(|c| c.id).collect();
            self.color = Some(ColorSpace::guess(&ids, self.saw_jfif, self.adobe_transform));
        }
        let cx = ScanContext {
            data: self.data,
            qtables: &self.qtables,
            dc_specs: &self.dc_specs,
            ac_specs: &self.ac_specs,
            restart_interval: self.restart_interval,
        };
        let next = decode_scan(&cx, &mut frame, seg, start);
        self.frame = Some(frame);
        if next.is_ok() {
            self.scans += 1;
        }
        next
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
            color.to_rgb_row(&rows, &mut rgb[y * w * 3..(y + 1) * w * 3], &mut planar);
        }
        Ok(Decoded { width: w, height: h, rgb })
    }
}
