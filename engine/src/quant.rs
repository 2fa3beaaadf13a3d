//! Weight-only quantization: the int8 and int4 formats the GEMM kernels read, on the host.
//!
//! * **int8**: symmetric, one f32 scale per row (output channel): `w ≈ q·s`, `q` in −127..=127,
//!   `s = max|w_row| / 127`. One byte per value, a row's values in order.
//! * **int4**: symmetric, one f32 scale per group of `G` consecutive values of a row (G = 32, 64
//!   or 128, dividing the row length): `w ≈ q·s`, `q` in −7..=7, `s = max|w_group| / 7`. Stored
//!   offset by 8 as a nibble (0..=15; 8 is zero), two per byte, the even column in the low
//!   nibble, so a little-endian `u32` holds 8 consecutive values, the first in its lowest bits.
//!
//! Symmetric (no zero point): trained weight rows are centred on zero, the dequantization is one
//! multiply, and the value zero (padding, pruned weights) is exact. Scales are f32, not f16: they
//! then hold any finite weight's range exactly, and cost 4 bytes per group (0.25 bits per value
//! at G = 128, against 4 bits for the values). Round to nearest, ties away from zero.
//!
//! The kernels read the same layout (`shaders/weights.wgsl`): a converted file's integers upload
//! as they are stored.

use crate::error::{Error, Result};
use crate::tensor::DType;

/// A quantized matrix on the host: `rows` rows of packed integers (`DType::bytes_for(cols)` bytes
/// each, no padding) and their scales (`scales_per_row` per row).
#[derive(Clone, Debug, PartialEq)]
pub struct Quantized {
    pub dtype: DType,
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<u8>,
    pub scales: Vec<f32>,
}

/// Scales per row of a `cols`-wide matrix in `dtype` (1 for int8, cols / G for int4); an error
/// naming `what` when the group does not divide the row or the dtype is not quantized.
pub fn scales_per_row(dtype: DType, cols: usize, what: &str) -> Result<usize> {
    dtype.scales_per_row(cols, what)
}

/// The largest integer magnitude of a format (127, 7).
fn levels(dtype: DType) -> f32 {
    if dtype == DType::Int8 {
        127.0
    } else {
        7.0
    }
}

/// Quantize a row-major `rows × cols` matrix; an error naming `what` on a non-finite value or a
/// group that does not divide `cols`.
pub fn quantize(dtype: DType, values: &[f32], rows: usize, cols: usize, what: &str) -> Result<Quantized> {
    let spr = scales_per_row(dtype, cols, what)?;
    if values.len() != rows * cols {
        return Err(Error::Shape(format!("`{what}`: {} values for a {rows} × {cols} matrix", values.len())));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(Error::Shape(format!(
            "`{what}`: value {} (row {}, column {}) is not finite and cannot be quantized",
            values[i],
            i / cols,
            i % cols
        )));
    }
    let group = cols / spr;
    let top = levels(dtype);
    let mut scales = Vec::with_capacity(rows * spr);
    let mut ints: Vec<i8> = Vec::with_capacity(rows * cols);
    for chunk in values.chunks_exact(group) {
        let max = chunk.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = max / top;
        scales.push(s);
        ints.extend(chunk.iter().map(|v| if s > 0.0 { (v / s).round().clamp(-top, top) as i8 } else { 0 }));
    }
    let data = match dtype {
        DType::Int8 => ints.iter().map(|&q| q as u8).collect(),
        _ => ints.chunks_exact(2).map(|p| ((p[0] + 8) as u8) | (((p[1] + 8) as u8) << 4)).collect(),
    };
    Ok(Quantized { dtype, rows, cols, data, scales })
}

/// The values a `rows × cols` weight of `dtype` uploaded from `values` reads back as in the
/// kernels: rounded to f16 / bf16, or quantized and dequantized (for CPU references).
pub fn read_back(dtype: DType, values: &[f32], rows: usize, cols: usize) -> Result<Vec<f32>> {
    if dtype.is_quantized() {
        Ok(quantize(dtype, values, rows, cols, "weight")?.dequantize())
    } else {
        Ok(values.iter().map(|&v| dtype.round(v)).collect())
    }
}

impl Quantized {
    /// The integer of row `r`, column `c`.
    pub fn int_at(&self, r: usize, c: usize) -> i32 {
        match self.dtype {
            DType::Int8 => self.data[r * self.cols + c] as i8 as i32,
            _ => {
                let b = self.data[(r * self.cols + c) / 2];
                (if c.is_multiple_of(2) { b & 15 } else { b >> 4 }) as i32 - 8
            }
        }
    }

    /// The value the kernels read at row `r`, column `c`: integer × scale.
    pub fn value_at(&self, r: usize, c: usize) -> f32 {
        let spr = self.scales.len() / self.rows.max(1);
        let group = self.cols / spr.max(1);
        self.int_at(r, c) as f32 * self.scales[r * spr + c / group]
    }

    /// Every value as the kernels read it, row-major.
    pub fn dequantize(&self) -> Vec<f32> {
        (0..self.rows).flat_map(|r| (0..self.cols).map(move |c| (r, c))).map(|(r, c)| self.value_at(r, c)).collect()
    }

    /// Check stored integers and scales against the shape a model expects: the byte count, the
    /// scale count, and finite, non-negative scales. Errors name `what`.
    pub fn check(dtype: DType, rows: usize, cols: usize, data: &[u8], scales: &[f32], what: &str) -> Result<()> {
        let spr = scales_per_row(dtype, cols, what)?;
        let bytes = rows * dtype.bytes_for(cols);
        if data.len() != bytes {
            return Err(Error::Shape(format!(
                "`{what}`: {} bytes of {} integers, expected {bytes} for a {rows} × {cols} matrix",
                data.len(),
                dtype.name()
            )));
        }
        if scales.len() != rows * spr {
            return Err(Error::Shape(format!(
                "`{what}`: {} scales, expected {} ({rows} rows × {spr} per row for {})",
                scales.len(),
                rows * spr,
                dtype.name()
            )));
        }
        if let Some(i) = scales.iter().position(|s| !s.is_finite() || *s < 0.0) {
            return Err(Error::Shape(format!(
                "`{what}`: scale {i} is {}; scales must be finite and non-negative (a corrupt or hand-edited file?)",
                scales[i]
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_and_int4_round_trip_within_half_a_step() {
        let (rows, cols) = (3, 64);
        let values: Vec<f32> = (0..rows * cols).map(|i| ((i * 37 % 101) as f32 - 50.0) / 17.0).collect();
        for dtype in [DType::Int8, DType::Int4 { group: 32 }, DType::Int4 { group: 64 }] {
            let q = quantize(dtype, &values, rows, cols, "w").unwrap();
            assert_eq!(q.data.len(), rows * dtype.bytes_for(cols));
            let back = q.dequantize();
            let spr = q.scales.len() / rows;
            for (i, (a, b)) in values.iter().zip(&back).enumerate() {
                let s = q.scales[(i / cols) * spr + (i % cols) / (cols / spr)];
                assert!((a - b).abs() <= 0.5 * s * 1.0001, "{dtype:?} value {i}: {a} vs {b} (scale {s})");
            }
            Quantized::check(dtype, rows, cols, &q.data, &q.scales, "w").unwrap();
        }
    }

    #[test]
    fn bad_shapes_and_values_are_refused_by_name() {
        let e = quantize(DType::Int4 { group: 128 }, &[0.0; 2 * 96], 2, 96, "m.w").unwrap_err().to_string();
        assert!(e.contains("m.w") && e.contains("do not divide"), "{e}");
        let e = quantize(DType::Int8, &[1.0, f32::NAN], 1, 2, "m.w").unwrap_err().to_string();
        assert!(e.contains("not finite") && e.contains("column 1"), "{e}");
        let e = Quantized::check(DType::Int8, 2, 4, &[0; 8], &[1.0, f32::INFINITY], "m.w").unwrap_err().to_string();
        assert!(e.contains("scale 1"), "{e}");
        let e = Quantized::check(DType::Int4 { group: 32 }, 2, 64, &[0; 63], &[1.0; 4], "m.w").unwrap_err();
        assert!(e.to_string().contains("63 bytes"), "{e}");
        assert!(quantize(DType::BF16, &[0.0], 1, 1, "m.w").is_err());
    }
}
