//! Scans: one SOS segment's entropy-coded data turned into samples (sequential scans, through the
//! IDCT at once) or into stored coefficients (progressive scans, jdphuff.c: DC and AC first and
//! refinement scans with end-of-band runs). Block decoding is libjpeg's (decode_mcu and its
//! progressive variants), and so is its handling of damaged data: DC predictions in `int`,
//! coefficients stored as 16-bit; a scan that runs into a marker early reads zero bits, and the
//! rest of that restart interval (or scan) is left as all-zero blocks, i.e. flat gray; a wrong
//! restart marker goes through jpeg_resync_to_restart's choices.

use super::bits::{next_marker, Bits, End};
use super::error::{invalid, Result};
use super::frame::{try_filled, Frame};
use super::huffman::{huff_spec, HuffSpec, Huffman};
use super::idct::idct_islow;
use super::zigzag::{natural, NATURAL};

/// The most blocks one MCU of an interleaved scan may hold (libjpeg's D_MAX_BLOCKS_IN_MCU).
const MAX_BLOCKS_IN_MCU: usize = 10;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum ScanKind {
    Sequential,
    DcFirst,
    DcRefine,
    AcFirst,
    AcRefine,
}

/// What a scan reads besides its own header: the file, and the tables and restart interval that
/// the segments before it defined.
pub(super) struct ScanContext<'a, 'd> {
    pub(super) data: &'a [u8],
    pub(super) qtables: &'d [Option<[u16; 64]>; 4],
    pub(super) dc_specs: &'d [Option<HuffSpec>; 4],
    pub(super) ac_specs: &'d [Option<HuffSpec>; 4],
    pub(super) restart_interval: usize,
}

/// Decode one scan whose header is `seg` into `frame`; its entropy-coded data starts at `start`.
/// Returns where the marker search goes on.
pub(super) fn decode_scan(cx: &ScanContext, frame: &mut Frame, seg: &[u8], start: usize) -> Result<usize> {
    let n = seg.first().copied().unwrap_or(0) as usize;
    if n == 0 || n > 4 || seg.len() != 1 + 2 * n + 3 {
        return invalid("bad scan header (SOS)");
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
            let Some(q) = cx.qtables[comp.tq] else {
                return invalid(format!("quantization table {} is not defined", comp.tq));
            };
            // libjpeg-turbo keeps the multipliers as 16-bit integers.
            comp.quant = Some(q.map(|v| v as i16));
        }
        let sequential = kind == ScanKind::Sequential;
        if matches!(kind, ScanKind::Sequential | ScanKind::DcFirst) {
            dc_tabs.push(Huffman::build(&huff_spec(cx.dc_specs, dc, false, sequential)?, true)?);
        }
        if matches!(kind, ScanKind::Sequential | ScanKind::AcFirst | ScanKind::AcRefine) {
            ac_tabs.push(Huffman::build(&huff_spec(cx.ac_specs, ac, true, sequential)?, false)?);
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

    let per_unit: usize =
        if single { 1 } else { members.iter().map(|m| frame.comps[m.0].h * frame.comps[m.0].v).sum() };
    frame.visits += (units * per_unit) as u64;
    let restart = cx.restart_interval;
    let mut bits = Bits::new(cx.data, start);
    let mut preds = [0i32; 4];
    let mut eobrun = 0u32;
    // libjpeg's "insufficient data": once a segment has run out, its remaining MCUs are left
    // alone (all-zero coefficient blocks, flat 128, in a sequential scan) until the next restart.
    let mut insufficient = false;
    let mut next_rst = 0u8;
    let mut coef = [0i16; 64];
    for u in 0..units {
        if restart > 0 && u > 0 && u % restart == 0 {
            let (b, reset) = process_restart(cx.data, &bits, next_rst)?;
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
    Ok(bits.pos)
}

/// Process a restart point (libjpeg's process_restart and read_restart_marker, with
/// jpeg_resync_to_restart's choices when the marker found is not the expected RSTn). Returns
/// the bit reader to go on with and whether the out-of-data state is cleared.
fn process_restart<'a>(data: &'a [u8], bits: &Bits<'a>, expected: u8) -> Result<(Bits<'a>, bool)> {
    let rst = |n: u8| 0xD0 + (n & 7);
    let mut pos = bits.pos;
    loop {
        let Some((m, after)) = next_marker(data, pos) else {
            return invalid("truncated (the file ends inside the image data)");
        };
        let before = after - 2;
        if m == rst(expected) {
            return Ok((Bits::new(data, after), true));
        }
        if m < 0xC0 {
            pos = after; // not a valid marker: skip it and look further
        } else if !(0xD0..=0xD7).contains(&m) || m == rst(expected + 1) || m == rst(expected + 2) {
            // A marker that ends the scan, or a later restart: leave it in place; the rest
            // of this interval reads as zero bits.
            let mut b = Bits::new(data, before);
            b.end = Some(End::Marker);
            return Ok((b, false));
        } else if m == rst(expected.wrapping_sub(1)) || m == rst(expected.wrapping_sub(2)) {
            pos = after; // an earlier restart: skip it
        } else {
            return Ok((Bits::new(data, after), true)); // taken as the expected one
        }
    }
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
