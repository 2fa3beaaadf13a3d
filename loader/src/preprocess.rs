//! Qwen3-VL image preprocessing, as `Qwen2VLImageProcessorFast` does it (docs/REFERENCE.md §3):
//! RGB8 → smart resize to multiples of patch·merge → antialiased bicubic (a = −0.5, in PyTorch's
//! uint8 integer arithmetic, which the fast processor runs) → (u8 − 127.5) / 127.5 → frame duplicated in time → patches in
//! merge-block order.

use crate::error::{LoadError, Result};

/// The largest image side accepted (camera views are far smaller; this bounds memory on bad input).
pub const MAX_SIDE: u32 = 16384;

/// An RGB image, 8 bits per channel, rows top to bottom, pixels interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8 {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Rgb8> {
        if width == 0 || height == 0 {
            return Err(LoadError::Image(format!("image of zero size ({width}×{height})")));
        }
        if data.len() != width * height * 3 {
            return Err(LoadError::Image(format!(
                "raw RGB8 image of {width}×{height} needs {} bytes, got {}",
                width * height * 3,
                data.len()
            )));
        }
        Ok(Rgb8 { width, height, data })
    }

    /// Decode PNG or JPEG bytes. Grayscale and RGBA images are converted to RGB (alpha dropped, as
    /// PIL's `convert("RGB")` does); anything else is refused. JPEGs go through [`crate::jpeg`],
    /// which matches Pillow's decode bit for bit; the JPEG kinds it does not handle (CMYK, 12-bit,
    /// arithmetic coding, …) fall back to the `image` crate, whose decode differs from Pillow's by
    /// a few LSB.
    pub fn decode(bytes: &[u8]) -> Result<Rgb8> {
        if crate::jpeg::is_jpeg(bytes) {
            let limits = crate::jpeg::Limits { max_side: MAX_SIDE, max_bytes: 1 << 30 };
            match crate::jpeg::decode_rgb(bytes, limits) {
                Ok(d) => return Rgb8::new(d.width, d.height, d.rgb),
                Err(crate::jpeg::JpegError::Unsupported(_)) => {} // the image crate below
                Err(crate::jpeg::JpegError::TooLarge(m)) => {
                    return Err(LoadError::Image(format!("image too large ({m}); downscale it first")))
                }
                Err(crate::jpeg::JpegError::Invalid(m)) => {
                    return Err(LoadError::Image(format!(
                        "cannot decode JPEG: {m}; check that the file is complete, or save it again as PNG or JPEG"
                    )))
                }
            }
        }
        let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| LoadError::Image(format!("cannot read: {e}")))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_SIDE);
        limits.max_image_height = Some(MAX_SIDE);
        limits.max_alloc = Some(1 << 30);
        reader.limits(limits);
        let img = reader.decode().map_err(|e| match e {
            image::ImageError::Limits(_) => LoadError::Image(format!(
                "image too large (at most {MAX_SIDE} pixels a side and 1 GiB decoded); downscale it first"
            )),
            e => LoadError::Image(format!("cannot decode (PNG and JPEG are supported): {e}")),
        })?;
        use image::ColorType as C;
        match img.color() {
            C::Rgb8 | C::Rgba8 | C::L8 | C::La8 => {}
            other => {
                return Err(LoadError::Image(format!(
                    "unsupported pixel format {other:?}; convert the image to 8-bit RGB first"
                )))
            }
        }
        let rgb = img.to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        Rgb8::new(w, h, rgb.into_raw())
    }

    /// Read and decode an image file.
    pub fn open(path: &std::path::Path) -> Result<Rgb8> {
        let bytes =
            std::fs::read(path).map_err(|e| LoadError::Image(format!("cannot read {}: {e}", path.display())))?;
        Rgb8::decode(&bytes).map_err(|e| match e {
            LoadError::Image(m) => LoadError::Image(format!("{}: {m}", path.display())),
            other => other,
        })
    }
}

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

/// The Keys cubic kernel with a = −0.5 (PIL's and PyTorch's antialiased bicubic).
fn bicubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Which library's integer arithmetic an antialiased bicubic resize reproduces bit for bit. Both
/// use the same normalized weights; they differ in how the weights become integers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Resampler {
    /// Pillow `Image.resize(.., BICUBIC)`: 22-bit fixed-point weights. Used for the policy's
    /// `image_size` resize, which training pipelines do with PIL.
    Pil,
    /// PyTorch's uint8 antialiased bicubic (what torchvision and `Qwen2VLImageProcessorFast` run on
    /// x86 with AVX2): int16 weights with the largest precision that keeps the largest weight below
    /// 2^15, chosen per pass.
    Torch,
}

/// Per output pixel along one axis: first input index and normalized f64 weights.
fn weights(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let max_taps = support.ceil() as usize * 2 + 1;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = (((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin).min(max_taps);
            let mut k: Vec<f64> = (0..xmax).map(|x| bicubic((x as f64 + xmin as f64 - center + 0.5) * ss)).collect();
            let ww: f64 = k.iter().sum();
            if ww != 0.0 {
                k.iter_mut().for_each(|v| *v /= ww);
            }
            (xmin, k)
        })
        .collect()
}

/// Integer weights and their precision in bits, as `Resampler` says.
fn quantize(w: Vec<(usize, Vec<f64>)>, r: Resampler) -> (Vec<(usize, Vec<i32>)>, u32) {
    let bits = match r {
        Resampler::Pil => 32 - 8 - 2,
        Resampler::Torch => {
            let max = w.iter().flat_map(|(_, k)| k.iter().copied()).fold(0.0, f64::max);
            let mut bits = 0;
            while bits < 22 && ((0.5 + max * (1u64 << (bits + 1)) as f64) as i64) < (1 << 15) {
                bits += 1;
            }
            bits
        }
    };
    let one = (1u64 << bits) as f64;
    let q = w
        .into_iter()
        .map(|(x0, k)| {
            let k = k.iter().map(|&v| if v < 0.0 { (-0.5 + v * one) as i32 } else { (0.5 + v * one) as i32 }).collect();
            (x0, k)
        })
        .collect();
    (q, bits)
}

/// One separable pass along x (`horizontal`) or y, into an 8-bit result.
fn pass(img: &Rgb8, out_w: usize, out_h: usize, horizontal: bool, r: Resampler) -> Rgb8 {
    let (in_len, out_len) = if horizontal { (img.width, out_w) } else { (img.height, out_h) };
    let (coef, bits) = quantize(weights(in_len, out_len), r);
    let round = 1i64 << (bits - 1);
    let mut out = vec![0u8; out_w * out_h * 3];
    for y in 0..out_h {
        for x in 0..out_w {
            let (i0, k) = &coef[if horizontal { x } else { y }];
            for c in 0..3 {
                let mut s = round;
                for (i, &w) in k.iter().enumerate() {
                    let (sx, sy) = if horizontal { (i0 + i, y) } else { (x, i0 + i) };
                    s += img.data[(sy * img.width + sx) * 3 + c] as i64 * w as i64;
                }
                out[(y * out_w + x) * 3 + c] = (s >> bits).clamp(0, 255) as u8;
            }
        }
    }
    Rgb8 { width: out_w, height: out_h, data: out }
}

/// Antialiased bicubic resize, bit-exact to `r`'s 8-bit arithmetic: a horizontal pass into an
/// 8-bit intermediate, then a vertical pass; a pass whose size does not change is skipped.
pub fn resize_bicubic(img: &Rgb8, width: usize, height: usize, r: Resampler) -> Rgb8 {
    let mut cur = img.clone();
    if width != cur.width {
        cur = pass(&cur, width, cur.height, true, r);
    }
    if height != cur.height {
        cur = pass(&cur, width, height, false, r);
    }
    cur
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

    /// Resize, normalize and patchify one still image.
    pub fn patches(&self, img: &Rgb8) -> Result<Patches> {
        let factor = self.patch_size * self.merge_size;
        let (h, w) = smart_resize(img.height, img.width, factor, self.min_pixels, self.max_pixels)?;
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
    use image::ImageEncoder;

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
    fn oversized_images_are_refused_before_decoding() {
        // A valid PNG header claiming 20000 × 1 pixels.
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&vec![0u8; 20000 * 3], 20000, 1, image::ExtendedColorType::Rgb8)
            .unwrap();
        let e = Rgb8::decode(&png).unwrap_err().to_string();
        assert!(e.contains("too large"), "{e}");
    }

    #[test]
    fn bad_images_are_refused() {
        assert!(Rgb8::new(0, 3, vec![]).unwrap_err().to_string().contains("zero size"));
        assert!(Rgb8::new(2, 2, vec![0; 11]).unwrap_err().to_string().contains("needs 12 bytes"));
        assert!(Rgb8::decode(b"not an image").unwrap_err().to_string().contains("cannot decode"));
    }
}
