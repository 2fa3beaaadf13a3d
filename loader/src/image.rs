//! RGB8 images: decoding PNG and JPEG files into them (JPEG through [`crate::jpeg`], bit-exact to
//! Pillow), and the antialiased bicubic resize bit-exact to Pillow's or PyTorch's 8-bit arithmetic.
//! These are operations on images, used by the Qwen preprocessing ([`crate::preprocess`]) and by
//! the policy's own `image_size` resize alike, so they live apart from either.

use crate::error::{LoadError, Result};

/// The largest image side accepted (camera views are far smaller; this bounds memory on bad input):
/// [`crate::limits::MAX_IMAGE_SIDE`].
pub const MAX_SIDE: u32 = crate::limits::MAX_IMAGE_SIDE as u32;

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
        if width.checked_mul(height).and_then(|n| n.checked_mul(3)) != Some(data.len()) {
            return Err(LoadError::Image(format!(
                "raw RGB8 image of {width}×{height} needs {} bytes, got {}",
                width.saturating_mul(height).saturating_mul(3),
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
            let limits = crate::jpeg::Limits {
                max_side: MAX_SIDE,
                max_pixels: crate::limits::MAX_IMAGE_PIXELS as u64,
                max_bytes: crate::limits::MAX_DECODED_IMAGE_BYTES,
            };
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
        let reader = || {
            ::image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| LoadError::Image(format!("cannot read: {e}")))
        };
        // The size from the header, against the pixel limit, before anything is decoded.
        let (w, h) = reader()?
            .into_dimensions()
            .map_err(|e| LoadError::Image(format!("cannot decode (PNG and JPEG are supported): {e}")))?;
        if let Err(LoadError::Config(m)) = crate::limits::check_image_size("its size", w as usize, h as usize) {
            return Err(LoadError::Image(format!("image too large: {m}")));
        }
        let mut reader = reader()?;
        let mut limits = ::image::Limits::default();
        limits.max_image_width = Some(MAX_SIDE);
        limits.max_image_height = Some(MAX_SIDE);
        limits.max_alloc = Some(crate::limits::MAX_DECODED_IMAGE_BYTES);
        reader.limits(limits);
        let img = reader.decode().map_err(|e| match e {
            ::image::ImageError::Limits(_) => LoadError::Image(format!(
                "image too large (at most {MAX_SIDE} pixels a side and 1 GiB decoded); downscale it first"
            )),
            e => LoadError::Image(format!("cannot decode (PNG and JPEG are supported): {e}")),
        })?;
        use ::image::ColorType as C;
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

    /// Read and decode an image file: a regular file (a device such as `/dev/zero` or a FIFO is
    /// refused) of at most [`crate::limits::MAX_IMAGE_FILE_BYTES`].
    pub fn open(path: &std::path::Path) -> Result<Rgb8> {
        let bytes = crate::files::read_capped(path, crate::limits::MAX_IMAGE_FILE_BYTES)
            .map_err(|e| LoadError::Image(format!("cannot read {}: {e}", path.display())))?;
        Rgb8::decode(&bytes).map_err(|e| match e {
            LoadError::Image(m) => LoadError::Image(format!("{}: {m}", path.display())),
            other => other,
        })
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use ::image::ImageEncoder;

    #[test]
    fn oversized_images_are_refused_before_decoding() {
        // A valid PNG header claiming 20000 × 1 pixels.
        let mut png = Vec::new();
        ::image::codecs::png::PngEncoder::new(&mut png)
            .write_image(&vec![0u8; 20000 * 3], 20000, 1, ::image::ExtendedColorType::Rgb8)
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
