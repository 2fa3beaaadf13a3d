//! Strided test tensors: an f32 view inside a wider buffer, so kernels must honour offsets and
//! strides and must not write beside the view.

use worldtokens_engine::{Engine, Tensor};

/// The view is columns `pad..pad + cols` of a (rows, cols + 2·pad) tensor. The columns beside it
/// hold a NaN whose bits are this tensor's own (a signalling NaN with a payload), so they poison
/// any read of them, and a write there — even of NaN computed from NaN, or of another tensor's
/// padding — changes them.
pub struct Strided {
    pub view: Tensor,
    pub wide: Tensor,
    pub pad: usize,
    pub sentinel: u32,
}

impl std::ops::Deref for Strided {
    type Target = Tensor;
    fn deref(&self) -> &Tensor {
        &self.view
    }
}

impl Strided {
    /// A (rows, cols) view holding `data`, `pad` poisoned columns each side.
    pub fn new(e: &Engine, name: &str, rows: usize, cols: usize, pad: usize, data: &[f32]) -> Strided {
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        // Exponent all ones, quiet bit clear, a non-zero payload of 22 bits.
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let sentinel = 0x7f80_0000 | (1 + n % 0x3f_fffe);
        let wide = e.zeros(name, &[rows, cols + 2 * pad]).unwrap();
        e.write(&wide, &vec![f32::from_bits(sentinel); rows * (cols + 2 * pad)]).unwrap();
        let view = wide.slice_cols(pad, cols).unwrap();
        e.write(&view, data).unwrap();
        Strided { view, wide, pad, sentinel }
    }

    /// The columns beside the view still hold the poison after the run.
    pub fn assert_padding_untouched(&self, e: &Engine, what: &str) {
        let (wide, cols) = (self.wide.cols(), self.view.cols());
        for (r, row) in e.read(&self.wide).unwrap().chunks(wide).enumerate() {
            for c in (0..self.pad).chain(self.pad + cols..wide) {
                assert_eq!(
                    row[c].to_bits(),
                    self.sentinel,
                    "{what}: row {r}, column {c} beside the {cols}-column view was written ({})",
                    row[c]
                );
            }
        }
    }
}
