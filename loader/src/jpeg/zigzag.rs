//! Coefficient order: JPEG codes the 64 coefficients of a block in zigzag order, and the
//! quantization tables, the entropy decoder and the block-smoothing check all map those positions to
//! natural (row-major) ones. One table for all of them, with libjpeg's treatment of positions past
//! the end.

/// Zigzag position → natural (row-major) position.
pub(super) const NATURAL: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6, 7, 14, 21,
    28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54,
    47, 55, 62, 63,
];

/// Zigzag position → natural position, with libjpeg's extra entries past the end (a corrupt run
/// can go beyond 63; libjpeg's table sends those to 63).
#[inline]
pub(super) fn natural(k: usize) -> usize {
    if k < 64 {
        NATURAL[k]
    } else {
        63
    }
}
