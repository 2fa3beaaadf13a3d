//! The JPEG decoder against Pillow 13.0.0's `Image.open(f).convert("RGB")` (fixtures from
//! tests/fixtures/generate_jpeg.py): every fixture marked "exact" bit-identical, the kinds left to
//! the image crate handed over and decoded within stated bounds, the kinds neither decoder reads
//! refused with a message, and damaged or hostile input refused without a panic.

use std::path::PathBuf;
use worldtokens_loader::jpeg::{decode_rgb, JpegError, Limits};
use worldtokens_loader::Rgb8;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/jpeg")
}

/// What index.json expects of a fixture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Expect {
    /// Bit-identical to Pillow.
    Exact,
    /// Unsupported here, decoded by the image crate (not exactly).
    Fallback,
    /// Unsupported here and by the image crate: an error with a message.
    Refused,
}

struct Case {
    name: String,
    size: (usize, usize),
    expect: Expect,
    png: bool,
    fnv: u64,
    what: String,
}

fn cases() -> Vec<Case> {
    let text = std::fs::read_to_string(dir().join("index.json")).expect("tests/fixtures/jpeg/index.json");
    let index: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut out: Vec<Case> = index["cases"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(name, c)| Case {
            name: name.clone(),
            size: (c["size"][0].as_u64().unwrap() as usize, c["size"][1].as_u64().unwrap() as usize),
            expect: match c["expect"].as_str().unwrap() {
                "exact" => Expect::Exact,
                "fallback" => Expect::Fallback,
                "refused" => Expect::Refused,
                other => panic!("{name}: unknown expectation `{other}`"),
            },
            png: c["png"].as_bool().unwrap(),
            fnv: u64::from_str_radix(c["rgb_fnv1a64"].as_str().unwrap(), 16).unwrap(),
            what: c["what"].as_str().unwrap().to_string(),
        })
        .collect();
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

fn jpeg(name: &str) -> Vec<u8> {
    std::fs::read(dir().join(format!("{name}.jpg"))).unwrap()
}

fn reference(case: &Case) -> Option<Vec<u8>> {
    case.png.then(|| {
        let r = Rgb8::open(&dir().join(format!("{}.png", case.name))).unwrap();
        assert_eq!((r.width, r.height), case.size, "{}: reference size", case.name);
        r.data
    })
}

fn fnv1a64(data: &[u8]) -> u64 {
    data.iter().fold(0xcbf29ce484222325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100000001b3))
}

/// (largest per-channel difference, number of differing values).
fn diff(a: &[u8], b: &[u8]) -> (i32, usize) {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold((0, 0), |(worst, n), (&x, &y)| {
        let d = (x as i32 - y as i32).abs();
        (worst.max(d), n + (d > 0) as usize)
    })
}

#[test]
fn fixtures_decode_bit_identically_to_pillow() {
    let cases = cases();
    // 27 of the 30 committed fixtures (index.json); the other three are the fallback and refused kinds.
    assert_eq!(cases.iter().filter(|c| c.expect == Expect::Exact).count(), 27, "expected the committed fixtures");
    let mut failures = Vec::new();
    for case in cases.iter().filter(|c| c.expect == Expect::Exact) {
        let got = match decode_rgb(&jpeg(&case.name), Limits::default()) {
            Ok(d) => d,
            Err(e) => {
                failures.push(format!("{}: {e}", case.name));
                continue;
            }
        };
        assert_eq!((got.width, got.height), case.size, "{}: size", case.name);
        let (worst, n) = match reference(case) {
            Some(want) => diff(&got.rgb, &want),
            None if fnv1a64(&got.rgb) == case.fnv => (0, 0),
            None => (-1, 0), // only a hash is committed: cannot say by how much
        };
        println!(
            "{:36} {:>4}×{:<4} max diff {worst:>2} LSB in {n:>6} values  ({})",
            case.name, case.size.0, case.size.1, case.what
        );
        assert_eq!(fnv1a64(&got.rgb) == case.fnv, worst == 0, "{}: hash and pixels disagree", case.name);
        if worst != 0 {
            failures.push(format!("{}: max difference {worst} LSB ({n} values)", case.name));
        }
    }
    assert!(failures.is_empty(), "not bit-identical to Pillow:\n{}", failures.join("\n"));
}

#[test]
fn rgb8_decode_takes_the_exact_path_for_jpeg() {
    for case in cases().iter().filter(|c| c.expect == Expect::Exact && c.png).take(6) {
        let img = Rgb8::decode(&jpeg(&case.name)).unwrap();
        assert_eq!((img.width, img.height), case.size);
        assert_eq!(diff(&img.data, &reference(case).unwrap()), (0, 0), "{}", case.name);
    }
}

/// Kinds the decoder does not handle (CMYK; a progressive file whose coefficients stay at
/// reduced precision, which libjpeg block-smooths) are Unsupported, and Rgb8::decode decodes them
/// through the image crate, within these bounds of Pillow's decode: (largest difference in LSB,
/// most values that may differ). Measured: CMYK 1 LSB in 30 of 4,608 values (the colour
/// conversion's rounding); the unrefined progressive file 6 LSB in 18,884 of 38,121 (the image
/// crate does not block-smooth). The image crate is pinned by Cargo.lock, so its output only moves
/// with an update; the bounds leave a little room for one.
const FALLBACK_BOUNDS: [(&str, i32, usize); 2] =
    [("coffee_48x32_cmyk", 2, 100), ("chelsea_131x97_progressive_unrefined", 8, 21_000)];

#[test]
fn unsupported_kinds_fall_back_to_the_image_crate() {
    let cases = cases();
    let fallback: Vec<&Case> = cases.iter().filter(|c| c.expect == Expect::Fallback).collect();
    assert_eq!(fallback.len(), FALLBACK_BOUNDS.len());
    for case in fallback {
        let bytes = jpeg(&case.name);
        match decode_rgb(&bytes, Limits::default()) {
            Err(JpegError::Unsupported(_)) => {}
            Err(e) => panic!("{}: expected Unsupported, got {e}", case.name),
            Ok(_) => panic!("{}: expected Unsupported, got an image", case.name),
        }
        let img = Rgb8::decode(&bytes).unwrap();
        assert_eq!((img.width, img.height), case.size);
        let (worst, n) = diff(&img.data, &reference(case).unwrap());
        let &(_, max_lsb, max_values) = FALLBACK_BOUNDS
            .iter()
            .find(|b| b.0 == case.name)
            .unwrap_or_else(|| panic!("{}: no stated bound for this fallback fixture", case.name));
        println!("{}: the fallback differs from Pillow by up to {worst} LSB in {n} values", case.name);
        assert!(
            worst <= max_lsb && n <= max_values,
            "{}: {worst} LSB in {n} values, bound {max_lsb} in {max_values}",
            case.name
        );
    }
}

/// Arithmetic-coded and 12-bit files: neither this decoder nor the image crate reads them, so
/// Rgb8::decode refuses them with a message (not an image, not a panic). The arithmetic file is a
/// fixture Pillow decodes; the 12-bit one a header (no tool here writes a 12-bit file).
#[test]
fn arithmetic_and_twelve_bit_files_are_refused() {
    let cases = cases();
    let refused: Vec<&Case> = cases.iter().filter(|c| c.expect == Expect::Refused).collect();
    assert_eq!(refused.len(), 1);
    let mut twelve = header(16, 16, &[(1, 0x11, 0), (2, 0x11, 0), (3, 0x11, 0)]);
    let sof = twelve.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    twelve[sof + 4] = 12;
    let files: Vec<(String, Vec<u8>, &str)> = refused
        .iter()
        .map(|c| (c.name.clone(), jpeg(&c.name), "arithmetic coding"))
        .chain([("12-bit header".to_string(), twelve, "12-bit samples")])
        .collect();
    for (name, bytes, why) in files {
        match decode_rgb(&bytes, Limits::default()) {
            Err(JpegError::Unsupported(m)) => assert!(m.contains(why), "{name}: {m}"),
            other => panic!("{name}: expected Unsupported, got {other:?}"),
        }
        let e = Rgb8::decode(&bytes).unwrap_err().to_string();
        assert!(e.contains("cannot decode"), "{name}: {e}");
    }
}

#[test]
fn truncated_files_are_errors() {
    for name in ["chelsea_131x97_q50_420", "coffee_390x70_q90_420_rst", "hand_three_scans", "tiny_5x9_420"] {
        let bytes = jpeg(name);
        let mut cuts: Vec<usize> = (0..40).map(|i| i * bytes.len() / 40).collect();
        cuts.extend([1, 2, 3, 4, 20, bytes.len() - 2, bytes.len() - 1]);
        for cut in cuts {
            let r = decode_rgb(&bytes[..cut], Limits::default());
            assert!(matches!(r, Err(JpegError::Invalid(_))), "{name} cut at {cut}/{}: {r:?}", bytes.len());
            let e = Rgb8::decode(&bytes[..cut]).unwrap_err().to_string();
            assert!(e.starts_with("image: "), "{e}");
        }
    }
}

/// What follows the image data: once a single scan has covered every component, Pillow has the
/// whole image, and only libjpeg's errors while reading on to EOI make it fail (each case below
/// was checked against Pillow 13.0.0).
#[test]
fn damaged_tails_behave_like_pillow() {
    let case = cases().into_iter().find(|c| c.name == "chelsea_131x97_q50_420").unwrap();
    let want = reference(&case).unwrap();
    let body = jpeg(&case.name);
    let body = &body[..body.len() - 2]; // without EOI
    let with = |tail: &[u8]| [body, tail].concat();
    // A comment segment running past the end of the file, no EOI: still the image.
    let got = decode_rgb(&with(&[0xFF, 0xFE, 0x40, 0x00, b'a', b'b']), Limits::default()).unwrap();
    assert_eq!(diff(&got.rgb, &want), (0, 0));
    // A valid table after the scan, then EOI: fine too.
    let mut dri = with(&[0xFF, 0xDD, 0x00, 0x04, 0x00, 0x10]);
    dri.extend([0xFF, 0xD9]);
    assert_eq!(diff(&decode_rgb(&dri, Limits::default()).unwrap().rgb, &want), (0, 0));
    // A second scan header, a second frame header, an unknown marker, a bad DRI: libjpeg errors.
    for tail in [
        &[0xFF, 0xDA, 0x00, 0x0C, 0x03, 1, 0, 2, 0x11, 3, 0x11, 0, 63, 0, 0xFF, 0xD9][..],
        &[0xFF, 0xC0, 0x00, 0x11, 8, 0, 1, 0, 1, 3, 1, 0x11, 0, 2, 0x11, 1, 3, 0x11, 1][..],
        &[0xFF, 0x02, 0xFF, 0xD9][..],
        &[0xFF, 0xDD, 0x00, 0x05, 0x00, 0x10, 0x00, 0xFF, 0xD9][..],
    ] {
        assert!(matches!(decode_rgb(&with(tail), Limits::default()), Err(JpegError::Invalid(_))), "{tail:02X?}");
    }
    // Nothing at all after the entropy-coded data: a truncation (see the module documentation).
    assert!(matches!(decode_rgb(body, Limits::default()), Err(JpegError::Invalid(_))));
    // A file of several scans needs its EOI (libjpeg reads all scans before the first row).
    let multi = jpeg("hand_three_scans");
    let cut = [&multi[..multi.len() - 2], &[0xFF, 0xFE, 0x40, 0x00][..]].concat();
    assert!(matches!(decode_rgb(&cut, Limits::default()), Err(JpegError::Invalid(_))));
    // Pillow only opens files starting FF D8 FF.
    let mut junk = jpeg(&case.name);
    junk.insert(2, 0x00);
    assert!(matches!(decode_rgb(&junk, Limits::default()), Err(JpegError::Invalid(_))));
}

/// A small deterministic generator (xorshift64*).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545f4914f6cdd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Random mutations of small fixtures; `JPEG_FUZZ_ITERS` (per fixture, default 300) runs more.
#[test]
fn mutated_files_never_panic() {
    let iters: usize = std::env::var("JPEG_FUZZ_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(300);
    let mut rng = Rng(std::env::var("JPEG_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0x9e3779b97f4a7c15));
    let (mut ok, mut err) = (0, 0);
    for name in [
        "tiny_5x9_420",
        "hand_chroma_finer",
        "hand_mixed_nodht",
        "hand_gray_2x2_rst",
        "tiny_2x17_422",
        "hand_three_scans",
        "coffee_390x70_q90_420_rst",
        "chelsea_131x97_progressive",
    ] {
        let bytes = jpeg(name);
        // The first ~620 bytes are headers (tables); weight mutations towards them.
        let header = bytes.len().min(640);
        for i in 0..iters {
            let mut b = bytes.clone();
            for _ in 0..1 + rng.below(4) {
                let at = if i % 2 == 0 { rng.below(header) } else { rng.below(b.len()) };
                match rng.below(4) {
                    0 => b[at] ^= 1 << rng.below(8),
                    1 => b[at] = rng.next() as u8,
                    2 => b[at] = 0xFF,
                    _ => b[at] = [0x00, 0x01, 0x10, 0x22, 0x44, 0xC0, 0xC4, 0xDA, 0xDD, 0xD9][rng.below(10)],
                }
            }
            let limits = Limits { max_side: 16384, max_pixels: 1 << 28, max_bytes: 64 << 20 };
            match decode_rgb(&b, limits) {
                Ok(d) => {
                    assert_eq!(d.rgb.len(), d.width * d.height * 3);
                    ok += 1
                }
                Err(_) => err += 1,
            }
        }
    }
    println!("mutated files: {ok} decoded, {err} refused");
}

#[test]
fn garbage_is_refused() {
    let mut rng = Rng(12345);
    for len in [0usize, 1, 2, 3, 10, 100, 1000, 5000] {
        for _ in 0..20 {
            let mut b: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
            if len >= 2 {
                b[0] = 0xFF;
                b[1] = 0xD8;
            }
            assert!(decode_rgb(&b, Limits::default()).is_err());
        }
    }
    assert!(matches!(decode_rgb(b"not a jpeg", Limits::default()), Err(JpegError::Invalid(_))));
}

/// A minimal JPEG header: SOI, one DQT, a SOF0 of the given size and components, SOS, data, EOI.
fn header(width: u16, height: u16, comps: &[(u8, u8, u8)]) -> Vec<u8> {
    let mut b = vec![0xFF, 0xD8, 0xFF, 0xDB, 0x00, 0x43, 0x00];
    b.extend([1u8; 64]);
    let n = comps.len() as u8;
    b.extend([0xFF, 0xC0, 0x00, 8 + 3 * n, 8]);
    b.extend(height.to_be_bytes());
    b.extend(width.to_be_bytes());
    b.push(n);
    for &(id, hv, tq) in comps {
        b.extend([id, hv, tq]);
    }
    b.extend([0xFF, 0xDA, 0x00, 6 + 2 * n, n]);
    for &(id, _, _) in comps {
        b.extend([id, 0x00]);
    }
    b.extend([0, 63, 0]);
    b.extend([0u8; 64]);
    b.extend([0xFF, 0xD9]);
    b
}

#[test]
fn huge_dimensions_are_refused_before_allocating() {
    let ycc = [(1, 0x22, 0), (2, 0x11, 0), (3, 0x11, 0)];
    let huge = header(65535, 65535, &ycc);
    match decode_rgb(&huge, Limits::default()) {
        Err(JpegError::TooLarge(m)) => assert!(m.contains("65535×65535"), "{m}"),
        other => panic!("{other:?}"),
    }
    // Even with the side limit lifted, the byte budget refuses it (before any allocation: the
    // planes alone would be ~6 GiB).
    let lifted = Limits { max_side: 65535, max_pixels: 1 << 32, max_bytes: 1 << 30 };
    assert!(matches!(decode_rgb(&huge, lifted), Err(JpegError::TooLarge(_))));
    let e = Rgb8::decode(&huge).unwrap_err().to_string();
    assert!(e.contains("too large"), "{e}");
    // A tiny version of the same header is a valid (gray) image: the data are all-zero codes.
    let small = decode_rgb(&header(16, 16, &ycc), Limits::default()).unwrap();
    assert_eq!((small.width, small.height), (16, 16));
}

#[test]
fn malformed_headers_are_errors() {
    let ycc = |hv: u8| [(1, hv, 0), (2, 0x11, 0), (3, 0x11, 0)];
    let invalid = |b: &[u8], what: &str| match decode_rgb(b, Limits::default()) {
        Err(JpegError::Invalid(m)) => println!("{what}: {m}"),
        other => panic!("{what}: expected Invalid, got {other:?}"),
    };
    invalid(&header(0, 16, &ycc(0x22)), "zero width");
    invalid(&header(16, 0, &ycc(0x22)), "zero height (DNL)");
    invalid(&header(16, 16, &ycc(0x05)), "sampling factor 0");
    invalid(&header(16, 16, &ycc(0x51)), "sampling factor 5");
    invalid(&header(16, 16, &[(1, 0x11, 0), (2, 0x11, 0)]), "two components");
    invalid(&header(16, 16, &[(1, 0x11, 7), (2, 0x11, 0), (3, 0x11, 0)]), "quantization table 7");
    invalid(&header(16, 16, &[(1, 0x11, 2), (2, 0x11, 0), (3, 0x11, 0)]), "undefined quantization table");
    invalid(&header(16, 16, &[(1, 0x22, 0), (2, 0x22, 0), (3, 0x22, 0)]), "12 blocks per MCU");
    match decode_rgb(&header(16, 16, &ycc(0x31)), Limits::default()) {
        Err(JpegError::Unsupported(_)) => {}
        other => panic!("sampling factor 3: {other:?}"),
    }
    let cmyk = header(16, 16, &[(1, 0x11, 0), (2, 0x11, 0), (3, 0x11, 0), (4, 0x11, 0)]);
    assert!(matches!(decode_rgb(&cmyk, Limits::default()), Err(JpegError::Unsupported(_))));
    let mut twelve = header(16, 16, &ycc(0x11));
    let sof = twelve.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    twelve[sof + 4] = 12;
    assert!(matches!(decode_rgb(&twelve, Limits::default()), Err(JpegError::Unsupported(_))));

    // Bogus Huffman tables: a slot defined with more codes than lengths allow, used by the scan.
    let mut bad_huff = header(16, 16, &ycc(0x11));
    let sof = bad_huff.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    let mut dht = vec![0xFF, 0xC4, 0x00, 19 + 3, 0x00, 3];
    dht.extend([0u8; 15]);
    dht.extend([0, 1, 2]);
    bad_huff.splice(sof..sof, dht);
    invalid(&bad_huff, "Huffman table with 3 one-bit codes");
    // A DC table whose symbols exceed 15.
    let mut bad_dc = header(16, 16, &ycc(0x11));
    let mut dht = vec![0xFF, 0xC4, 0x00, 19 + 1, 0x00, 1];
    dht.extend([0u8; 15]);
    dht.push(16);
    bad_dc.splice(sof..sof, dht);
    invalid(&bad_dc, "DC symbol 16");
    // Huffman table slot 2 used without a definition (slots 0 and 1 have standard defaults).
    let mut no_table = header(16, 16, &ycc(0x11));
    let sos = no_table.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    no_table[sos + 6] = 0x22;
    invalid(&no_table, "undefined Huffman table 2");
    // SOS before SOF; scan naming an unknown component; duplicate SOF.
    let mut no_sof = header(16, 16, &ycc(0x11));
    let sof_len = 2 + 8 + 9;
    no_sof.drain(sof..sof + sof_len);
    invalid(&no_sof, "SOS without SOF");
    let mut bad_id = header(16, 16, &ycc(0x11));
    bad_id[sos + 5] = 9;
    invalid(&bad_id, "unknown component id");
    let mut two_sof = header(16, 16, &ycc(0x11));
    let sof_bytes = two_sof[sof..sof + sof_len].to_vec();
    two_sof.splice(sof..sof, sof_bytes);
    invalid(&two_sof, "two SOF");
    // A segment length running past the end of the file.
    let mut long = header(16, 16, &ycc(0x11));
    long[5] = 0xFF;
    invalid(&long, "DQT length past the end");
}

/// Compare with Pillow on a folder of JPEGs prepared by `generate_jpeg.py --decode-dir DIR`:
/// `JPEG_DIFF_DIR=DIR cargo test --release -p worldtokens-loader --test jpeg pillow_differential
/// -- --ignored --nocapture`. Fails if a file both decode comes out different.
#[test]
#[ignore = "needs JPEG_DIFF_DIR, a folder from generate_jpeg.py --decode-dir"]
fn pillow_differential() {
    let folder = std::env::var("JPEG_DIFF_DIR").expect("set JPEG_DIFF_DIR (see this test's documentation)");
    let folder = PathBuf::from(folder);
    let mut names: Vec<PathBuf> = std::fs::read_dir(&folder)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    names.sort();
    let (mut exact, mut unsupported, mut we_refuse, mut pillow_refuses, mut both_refuse) = (0, 0, 0, 0, 0);
    let mut differ = Vec::new();
    let mut reasons = std::collections::BTreeMap::new();
    for path in &names {
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(folder.join(format!("{stem}.pillow.json"))).unwrap())
                .unwrap();
        let ours = decode_rgb(&std::fs::read(path).unwrap(), Limits::default());
        let pillow_ok = meta.get("size").is_some();
        match (ours, pillow_ok) {
            (Err(JpegError::Unsupported(_)), _) => unsupported += 1,
            (Err(e), true) => {
                we_refuse += 1;
                // Group by message, without the numbers.
                let key: String = e.to_string().chars().filter(|c| !c.is_ascii_digit()).collect();
                *reasons.entry(key).or_insert(0usize) += 1;
                if std::env::var("JPEG_DIFF_VERBOSE").is_ok() {
                    println!("{stem}: {e}");
                }
            }
            (Err(_), false) => both_refuse += 1,
            (Ok(_), false) => {
                pillow_refuses += 1;
                if std::env::var("JPEG_DIFF_VERBOSE").is_ok() {
                    println!("{stem}: decoded here, Pillow: {}", meta["error"]);
                }
            }
            (Ok(d), true) => {
                let want = std::fs::read(folder.join(format!("{stem}.pillow.rgb"))).unwrap();
                let size = (meta["size"][0].as_u64().unwrap() as usize, meta["size"][1].as_u64().unwrap() as usize);
                if (d.width, d.height) != size {
                    differ.push(format!("{stem}: size {}×{} vs {}×{}", d.width, d.height, size.0, size.1));
                    continue;
                }
                match diff(&d.rgb, &want) {
                    (0, _) => exact += 1,
                    (worst, n) => differ.push(format!("{stem}: up to {worst} LSB in {n} values")),
                }
            }
        }
    }
    println!(
        "{} files: {exact} identical, {} different, {unsupported} left to the fallback, {we_refuse} refused here but \
         decoded by Pillow, {pillow_refuses} decoded here but refused by Pillow, {both_refuse} refused by both",
        names.len(),
        differ.len()
    );
    for (why, n) in &reasons {
        println!("  refused here, decoded by Pillow: {n:>5} × {why}");
    }
    assert!(differ.is_empty(), "decoded differently from Pillow:\n{}", differ.join("\n"));
}

/// Rough decode speed, ours and the image crate's: `cargo test --release -p worldtokens-loader
/// --test jpeg -- --ignored --nocapture`.
#[test]
#[ignore = "a timing, for --release runs"]
fn decode_speed() {
    let bytes = jpeg("astronaut_480x360_q75_420");
    let time = |f: &dyn Fn()| {
        f();
        let n = 50;
        let t = std::time::Instant::now();
        for _ in 0..n {
            f();
        }
        t.elapsed().as_secs_f64() * 1000.0 / n as f64
    };
    let ours = time(&|| {
        std::hint::black_box(decode_rgb(&bytes, Limits::default()).unwrap());
    });
    let theirs = time(&|| {
        std::hint::black_box(image::load_from_memory(&bytes).unwrap().to_rgb8());
    });
    println!("480×360 4:2:0: this decoder {ours:.2} ms, image crate (zune-jpeg) {theirs:.2} ms");
}
