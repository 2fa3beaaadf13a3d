//! The frame being decoded: its size and MCU layout, and per component the sampling factors, the
//! sample plane (and, for a progressive file, the coefficients and the precision each was coded
//! with). The scans write into it, the upsampler reads it; the block-smoothing check (which
//! progressive files this decoder leaves to another one) reads the progression it records.

use super::error::{JpegError, Result};
use super::zigzag::NATURAL;

pub(super) struct Component {
    pub(super) id: u8,
    pub(super) h: usize,
    pub(super) v: usize,
    pub(super) tq: usize,
    /// Quantization table (natural order), latched when the component's scan starts.
    pub(super) quant: Option<[i16; 64]>,
    /// Samples at the component's resolution, padded to whole MCUs.
    pub(super) plane: Vec<u8>,
    pub(super) stride: usize,
    /// The component's real size: ceil(width · h / hmax) × ceil(height · v / vmax).
    pub(super) dw: usize,
    pub(super) dh: usize,
    pub(super) scanned: bool,
    /// Progressive files: the coefficients of every block (natural order, 64 per block, blocks
    /// row by row over the padded plane), and per zigzag position the last Al it was coded
    /// with (-1: never), as libjpeg's coef_bits.
    pub(super) coefs: Vec<i16>,
    pub(super) coef_bits: [i32; 64],
}

pub(super) struct Frame {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) comps: Vec<Component>,
    pub(super) hmax: usize,
    pub(super) vmax: usize,
    pub(super) mcux: usize,
    pub(super) mcuy: usize,
    pub(super) allocated: bool,
    pub(super) progressive: bool,
    /// Blocks decoded by the scans so far (bounded per block of the frame, see `limits`).
    pub(super) visits: u64,
}

impl Frame {
    /// 8×8 blocks of all components' padded planes.
    pub(super) fn blocks(&self) -> u64 {
        self.comps.iter().map(|c| (c.stride / 8 * self.mcuy * c.v) as u64).sum()
    }
}

/// A vector of `n` copies of `v`, or TooLarge where the allocation fails.
pub(super) fn try_filled<T: Clone>(n: usize, v: T) -> Result<Vec<T>> {
    let mut out = Vec::new();
    if out.try_reserve_exact(n).is_err() {
        return Err(JpegError::TooLarge(format!("cannot allocate {n} samples")));
    }
    out.resize(n, v);
    Ok(out)
}

/// Whether libjpeg would decode this (fully read) progressive image with block smoothing
/// (jdcoefct.c's smoothing_ok, do_block_smoothing being on by default): every component has a
/// quantization table whose DC and first nine AC entries are nonzero and has had a DC scan, and
/// some component's AC coefficients 1..=9 (zigzag) did not end at full precision.
pub(super) fn needs_block_smoothing(frame: &Frame) -> bool {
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
