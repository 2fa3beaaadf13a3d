//! The image preprocessing against transformers' Qwen2VLImageProcessorFast (fixtures from
//! tests/fixtures/generate_preprocess.py, real photographs of several sizes and aspect ratios):
//! grid sizes exact, the resized image exact (the requirement is ≤ 1 LSB), and the whole
//! pixel-value tensor exact.

use std::path::PathBuf;
use worldtokens_loader::{PreprocessConfig, Rgb8};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/preprocess")
}

fn names() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(fixtures())
        .expect("fixtures folder")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix(".safetensors").map(str::to_string))
        .collect();
    v.sort();
    v
}

#[test]
fn matches_the_reference_processor() {
    let names = names();
    assert!(names.len() >= 6, "expected the committed fixtures, found {names:?}");
    let cfg = PreprocessConfig::default();
    for name in names {
        let dir = fixtures();
        let input = Rgb8::open(&dir.join(format!("{name}.png"))).unwrap();
        let want = Rgb8::open(&dir.join(format!("{name}.resized.png"))).unwrap();
        let bytes = std::fs::read(dir.join(format!("{name}.safetensors"))).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let grid: Vec<i64> = st
            .tensor("image_grid_thw")
            .unwrap()
            .data()
            .chunks(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let head: Vec<f32> = st
            .tensor("pixel_values_head")
            .unwrap()
            .data()
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();

        let got = cfg.patches(&input).unwrap();
        assert_eq!(got.grid_thw.map(|v| v as i64).to_vec(), grid, "{name}: grid");
        assert_eq!((got.resized.width, got.resized.height), (want.width, want.height), "{name}: resized size");
        let (mut off, mut worst) = (0usize, 0i32);
        for (a, b) in got.resized.data.iter().zip(&want.data) {
            let d = (*a as i32 - *b as i32).abs();
            off += (d > 0) as usize;
            worst = worst.max(d);
        }
        assert!(worst <= 1, "{name}: resized pixels differ by up to {worst} LSB ({off} values)");
        // The fixtures come from PyTorch's x86 AVX2 uint8 path, which Resampler::Torch reproduces
        // exactly; any difference at all means the arithmetic drifted.
        assert_eq!(off, 0, "{name}: {off} resized values differ by 1 LSB");
        eprintln!(
            "{name}: {}×{} → {}×{}, {off} of {} values 1 LSB off",
            input.width,
            input.height,
            want.width,
            want.height,
            want.data.len()
        );
        // Pixel values, the whole tensor: the fixture holds the processor's first 4 rows and its
        // resized image, which the generator recovered from the full pixel_values and checked to
        // give them back bit for bit (`(u8 − 127.5) / 127.5`, patchified as
        // `reshape(t, gh/2, gw/2, 2, 2, 3, 2, 16, 16)`); the reference tensor is rebuilt from it
        // with that layout, and anchored to the stored rows.
        let want_all = pixel_values_from_resized(&want, grid[1] as usize, grid[2] as usize);
        assert_eq!(&want_all[..head.len()], &head[..], "{name}: the rebuilt reference's first rows");
        assert_eq!(got.values.len(), want_all.len(), "{name}: pixel_values size");
        let off = got.values.iter().zip(&want_all).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(off, 0, "{name}: {off} of {} pixel values differ", want_all.len());
    }
}

/// The processor's pixel_values for one image from its resized image, in the layout of
/// generate_preprocess.py: rows in 2×2 merge-block order, each row (channel, temporal copy, y, x).
fn pixel_values_from_resized(img: &Rgb8, gh: usize, gw: usize) -> Vec<f32> {
    let (m, p) = (2, 16);
    assert_eq!((img.width, img.height), (gw * p, gh * p));
    let mut out = Vec::with_capacity(gh * gw * 3 * 2 * p * p);
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for ih in 0..m {
                for iw in 0..m {
                    for c in 0..3 {
                        for _temporal in 0..2 {
                            for y in 0..p {
                                for x in 0..p {
                                    let (row, col) = ((bh * m + ih) * p + y, (bw * m + iw) * p + x);
                                    let u8 = img.data[(row * img.width + col) * 3 + c];
                                    out.push((u8 as f32 - 127.5) / 127.5);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    out
}
