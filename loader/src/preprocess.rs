//! Qwen3-VL image preprocessing, as `Qwen2VLImageProcessorFast` does it (docs/REFERENCE.md §3):
//! RGB8 → smart resize to multiples of patch·merge → antialiased bicubic (a = −0.5, in PyTorch's
//! uint8 integer arithmetic, which the fast processor runs) → (u8 − 127.5) / 127.5 → frame duplicated in time → patches in
//! merge-block order.
//!
//! The images themselves (decoding, the bicubic resize) are in [`crate::image`].

use crate::error::{LoadError, Result};
// Also re-exported here, at the paths they had before they moved to `crate::image`.
pub use crate::image::{resize_bicubic, Resampler, Rgb8, MAX_SIDE};

/// The processor settings that matter for the policy (from `preprocessor_config.json`).
#[derive(Clone, Debug, PartialEq)]
pub struct PreprocessConfig {
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    /// `size.shortest_edge`: the minimum pixel count.
    pub min_pixels: usize,
    /// `size.longest_edge`: the maximum pixel count.
    pub max_pixels: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
}

impl Default for PreprocessConfig {
    /// Qwen3-VL's `preprocessor_config.json`.
    fn default() -> Self {
        PreprocessConfig {
            patch_size: 16,
            temporal_patch_size: 2,
            merge_size: 2,
            min_pixels: 65536,
            max_pixels: 16777216,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
        }
    }
}

/// Python's `round` (half to even) for non-negative values.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc() - 0.5).abs() < f64::EPSILON * x.abs().max(1.0) && r % 2.0 != 0.0 {
        r - 1.0
    } else {
        r
    }
}

/// Target (height, width): multiples of `factor` with the pixel count in [min_pixels, max_pixels]
/// and the aspect ratio kept (transformers `smart_resize`).
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize)> {
    if height == 0 || width == 0 {
        return Err(LoadError::Image(format!("image of zero size ({width}×{height})")));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(LoadError::Image(format!("aspect ratio of {width}×{height} is over 200; crop the image")));
    }
    let mut hb = (round_half_even(h / f) * f).max(f);
    let mut wb = (round_half_even(w / f) * f).max(f);
    if hb * wb > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        hb = f.max((h / beta / f).floor() * f);
        wb = f.max((w / beta / f).floor() * f);
    } else if hb * wb < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        hb = (h * beta / f).ceil() * f;
        wb = (w * beta / f).ceil() * f;
    }
    Ok((hb as usize, wb as usize))
}

/// One view as the vision tower consumes it.
#[derive(Clone, Debug, PartialEq)]
pub struct Patches {
    /// (t·h·w, C·T·P·P) f32, rows in merge-block order.
    pub values: Vec<f32>,
    /// (t, h, w) in patches.
    pub grid_thw: [usize; 3],
    /// The resized image the patches were cut from.
    pub resized: Rgb8,
}

impl Patches {
    pub fn rows(&self) -> usize {
        self.grid_thw.iter().product()
    }
}

impl PreprocessConfig {
    /// Width of one patch row: C · T · P · P (1536 for Qwen3-VL).
    pub fn patch_dim(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// The size (height, width) that an image of `width` × `height` is resized to before it is cut
    /// into patches: [`smart_resize`] to multiples of patch · merge within the pixel bounds.
    fn resized_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        let factor = self.patch_size * self.merge_size;
        smart_resize(height, width, factor, self.min_pixels, self.max_pixels)
    }

    /// The (t, h, w) patch grid that [`PreprocessConfig::patches`] gives an image of `width` ×
    /// `height` (its `grid_thw`), computed from the size alone, with the same errors for sizes it
    /// refuses (zero, or an aspect ratio over 200).
    pub fn grid(&self, width: usize, height: usize) -> Result<[usize; 3]> {
        let (h, w) = self.resized_size(width, height)?;
        Ok([1, h / self.patch_size, w / self.patch_size])
    }

    /// Resize, normalize and patchify one still image.
    pub fn patches(&self, img: &Rgb8) -> Result<Patches> {
        let (h, w) = self.resized_size(img.width, img.height)?;
        let resized = resize_bicubic(img, w, h, Resampler::Torch);
        let (p, t, m) = (self.patch_size, self.temporal_patch_size, self.merge_size);
        let (gh, gw) = (h / p, w / p);
        let dim = self.patch_dim();
        let mut values = Vec::with_capacity(gh * gw * dim);
        // Normalization exactly as the fast processor: (v/255 − mean)/std fused into one affine
        // map computed in f32, which for mean = std = 0.5 is (v − 127.5) / 127.5.
        let norm = |c: usize, v: u8| -> f32 {
            let scale = 255.0f32 * self.image_std[c];
            let shift = 255.0f32 * self.image_mean[c];
            (v as f32 - shift) / scale
        };
        for br in 0..gh / m {
            for bc in 0..gw / m {
                for ir in 0..m {
                    for ic in 0..m {
                        let (pr, pc) = (br * m + ir, bc * m + ic);
                        for c in 0..3 {
                            for _frame in 0..t {
                                for y in 0..p {
                                    let row = (pr * p + y) * w;
                                    for x in 0..p {
                                        values.push(norm(c, resized.data[(row + pc * p + x) * 3 + c]));
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok(Patches { values, grid_thw: [1, gh, gw], resized })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_table() {
        // docs/REFERENCE.md §3.2, verified against transformers.
        let f = |h, w| smart_resize(h, w, 32, 65536, 16777216).unwrap();
        assert_eq!(f(224, 224), (256, 256));
        assert_eq!(f(256, 256), (256, 256));
        assert_eq!(f(128, 128), (256, 256));
        assert_eq!(f(200, 300), (224, 320));
        assert_eq!(f(480, 640), (480, 640));
        assert!(smart_resize(0, 5, 32, 1, 10).is_err());
        assert!(smart_resize(1, 500, 32, 1, 1 << 30).unwrap_err().to_string().contains("aspect ratio"));
    }

    #[test]
    fn python_round_is_half_to_even() {
        assert_eq!(round_half_even(0.5), 0.0);
        assert_eq!(round_half_even(1.5), 2.0);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(7.0), 7.0);
        assert_eq!(round_half_even(7.4), 7.0);
    }

    #[test]
    fn patches_are_in_merge_block_order() {
        // A 64×64 image whose pixel value encodes its patch (row, col): after the (identity) resize
        // each row of the output must hold one patch, listed block by block.
        let cfg = PreprocessConfig { min_pixels: 64 * 64, ..Default::default() };
        let mut data = vec![0u8; 64 * 64 * 3];
        for y in 0..64 {
            for x in 0..64 {
                let v = ((y / 16) * 4 + x / 16) as u8 * 10;
                data[(y * 64 + x) * 3..(y * 64 + x) * 3 + 3].copy_from_slice(&[v, v, v]);
            }
        }
        let p = cfg.patches(&Rgb8::new(64, 64, data).unwrap()).unwrap();
        assert_eq!(p.grid_thw, [1, 4, 4]);
        let dim = cfg.patch_dim();
        let patch_of_row: Vec<usize> =
            (0..16).map(|r| ((p.values[r * dim] * 127.5 + 127.5).round() as usize) / 10).collect();
        // Block (0,0): patches (0,0) (0,1) (1,0) (1,1) → ids 0 1 4 5; block (0,1): 2 3 6 7; …
        assert_eq!(patch_of_row, [0, 1, 4, 5, 2, 3, 6, 7, 8, 9, 12, 13, 10, 11, 14, 15]);
        // Both temporal frames are the same image.
        let half = dim / 6; // one (frame, channel) plane of 16×16
        assert_eq!(p.values[0..half], p.values[half..2 * half]);
    }

    #[test]
    fn normalization_is_the_fast_processors() {
        let cfg = PreprocessConfig::default();
        let img = Rgb8::new(32, 32, (0..32 * 32 * 3).map(|i| (i % 256) as u8).collect()).unwrap();
        let p = cfg.patches(&img).unwrap();
        let v = 200u8;
        let want = (v as f32 - 127.5) / 127.5;
        assert!(p.values.contains(&want));
        assert!(p.values.iter().all(|&x| (-1.0..=1.0).contains(&x)));
    }

    #[test]
    fn grid_is_the_grid_of_preprocessing() {
        // Awkward sizes (odd, prime, very wide, below min_pixels) under the default config and
        // under one whose max_pixels forces a downscale; grid(w, h) must equal what preprocessing
        // a blank image of that size yields, errors included.
        let small = PreprocessConfig { min_pixels: 32 * 32, max_pixels: 128 * 128, ..Default::default() };
        let sizes = [(224, 224), (200, 300), (31, 97), (1000, 17), (97, 31), (1, 1), (640, 480), (500, 1), (1, 300)];
        for cfg in [PreprocessConfig::default(), small] {
            for (w, h) in sizes {
                let blank = Rgb8::new(w, h, vec![0; w * h * 3]).unwrap();
                match (cfg.grid(w, h), cfg.patches(&blank)) {
                    (Ok(g), Ok(p)) => assert_eq!(g, p.grid_thw, "{w}×{h}"),
                    (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "{w}×{h}"),
                    (g, p) => panic!("{w}×{h}: grid {g:?}, patches {:?}", p.map(|p| p.grid_thw)),
                }
            }
        }
        // The refused sizes are refused, with the messages preprocessing gives.
        let cfg = PreprocessConfig::default();
        assert!(cfg.grid(500, 1).unwrap_err().to_string().contains("aspect ratio"));
        let zero = cfg.grid(0, 5).unwrap_err().to_string();
        assert_eq!(zero, Rgb8::new(0, 5, vec![]).unwrap_err().to_string());
    }
}
