//! Issue 13, "never a plausible wrong action", on the loader's side: sizes from files are checked
//! against the stated limits before anything is allocated (class 2); small files cannot demand
//! unbounded work (class 3: a pickle that shares one long name, a JPEG with too many scans, an
//! endless image "file"); the paths a package names stay inside it (class 4); silent fallbacks
//! and loose cross-checks are errors or notes (class 5); written files never clobber the user's
//! (class 6); and non-finite weights are refused by the one shared scan.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use worldtokens_loader::checkpoint::first_non_finite;
use worldtokens_loader::jpeg::{decode_rgb, JpegError, Limits};
use worldtokens_loader::package::Configs;
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};
use worldtokens_loader::{
    files, limits, ActionStatistics, Checkpoint, FileDtype, PolicyConfig, PreprocessConfig, PtArchive, Qwen3VlConfig,
    Rgb8,
};
use worldtokens_test_support::fixture;

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wt-bad-input-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn text(rel: &str) -> String {
    std::fs::read_to_string(fixture(rel)).unwrap()
}

/// The text files of a small valid package (tiny-a's VLM, a small policy), with `edit` applied.
fn configs(edit: impl FnOnce(&mut Vec<(String, String)>)) -> Result<Configs, String> {
    let mut files = vec![
        ("config.json".to_string(), text("qwen3vl/tiny-a/config.json")),
        ("tokenizer.json".to_string(), text("qwen3vl/tiny-a/tokenizer.json")),
        ("preprocessor_config.json".to_string(), text("qwen3vl/tiny-a/preprocessor_config.json")),
        ("policy_config.json".to_string(), POLICY.to_string()),
        ("dataset_statistics.json".to_string(), STATS.to_string()),
    ];
    edit(&mut files);
    Configs::parse("pkg", files).map_err(|e| e.to_string())
}

/// The error of `configs(edit)`.
fn refused(edit: impl FnOnce(&mut Vec<(String, String)>)) -> String {
    configs(edit).map(|_| ()).unwrap_err()
}

const POLICY: &str = r#"{"world_adapter": {"num_queries": 12, "num_layers": 2, "hidden_size": 48, "num_heads": 4, "ffn_size": 56},
    "action_head": {"hidden_size": 48, "num_heads": 4, "num_layers": 4, "output_dim": 40, "mlp_hidden_size": 56,
                    "num_future_tokens": 6, "max_seq_len": 32, "action_dim": 7, "state_dim": 5, "action_horizon": 8},
    "cameras": ["agentview", "wrist"]}"#;
const STATS: &str = r#"{"tiny": {"action": {"min": [-1, -1, -1, -2, -2, -2, 0], "max": [1, 1, 1, 2, 2, 2, 1]}}}"#;

fn set(files: &mut [(String, String)], name: &str, value: String) {
    files.iter_mut().find(|(n, _)| n == name).unwrap().1 = value;
}

fn json_edit(files: &mut [(String, String)], name: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let f = files.iter_mut().find(|(n, _)| n == name).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&f.1).unwrap();
    edit(&mut v);
    f.1 = v.to_string();
}

// ---------------------------------------------------------------------------------------------
// Class 2: sizes from files are checked against stated limits before anything is allocated.

#[test]
fn absurd_config_sizes_are_refused_with_the_limit() {
    assert!(configs(|_| {}).is_ok(), "the valid package parses");
    // policy_config.json: an image_size of 10⁶ × 10⁶ would resize every view to 3 TB.
    let e = refused(|f| {
        json_edit(f, "policy_config.json", |v| v["image_size"] = serde_json::json!([1_000_000, 1_000_000]))
    });
    assert!(e.contains("image_size 1000000×1000000") && e.contains("16384 pixels a side"), "{e}");
    // preprocessor_config.json: a min_pixels that upsizes every view past memory.
    let e = refused(|f| {
        json_edit(f, "preprocessor_config.json", |v| v["size"]["shortest_edge"] = serde_json::json!(1u64 << 40))
    });
    assert!(e.contains("min_pixels") && e.contains(&limits::MAX_IMAGE_PIXELS.to_string()), "{e}");
    // config.json: 10⁹ layers, a 10¹² vocabulary, a huge patch; policy_config.json: 10⁹ blocks.
    for (file, path, value, says) in [
        ("config.json", &["text_config", "num_hidden_layers"][..], 1_000_000_000u64, "num_hidden_layers"),
        ("config.json", &["text_config", "vocab_size"], 1 << 40, "vocab_size"),
        ("config.json", &["vision_config", "patch_size"], 1 << 20, "patch_size"),
        ("config.json", &["vision_config", "depth"], 1 << 30, "depth"),
        ("policy_config.json", &["world_adapter", "num_layers"], 1_000_000_000, "world_adapter.num_layers"),
        ("policy_config.json", &["action_head", "action_horizon"], 1 << 40, "action_horizon"),
        ("policy_config.json", &["action_head", "max_seq_len"], 1 << 40, "max_seq_len"),
    ] {
        let e = refused(|f| {
            json_edit(f, file, |v| {
                let mut at = v;
                for k in &path[..path.len() - 1] {
                    at = &mut at[*k];
                }
                at[path[path.len() - 1]] = serde_json::json!(value);
            })
        });
        assert!(e.contains(says) && e.contains("over this engine's limit"), "{file} {path:?}: {e}");
    }
    // The same limits hold for each parser on its own.
    assert!(PolicyConfig::parse(r#"{"image_size": [1000000, 1000000]}"#).is_err());
    assert!(PreprocessConfig::parse(r#"{"min_pixels": 1000000000000, "max_pixels": 2000000000000}"#).is_err());
    let e = Qwen3VlConfig::parse(&text("qwen3vl/tiny-a/config.json").replace("\"depth\": 3", "\"depth\": 1000000000"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("vision_config.depth"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Class 3: small files cannot demand unbounded work.

/// A stored (uncompressed) zip of these entries, as torch writes them (sizes in the central directory).
fn zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let (mut out, mut cd) = (Vec::new(), Vec::new());
    for (name, data) in entries {
        let at = out.len() as u32;
        let len = (data.len() as u32).to_le_bytes();
        out.extend(0x0403_4b50u32.to_le_bytes());
        out.extend([20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        out.extend(len);
        out.extend(len);
        out.extend((name.len() as u16).to_le_bytes());
        out.extend([0, 0]);
        out.extend(name.as_bytes());
        out.extend(*data);
        cd.extend(0x0201_4b50u32.to_le_bytes());
        cd.extend([20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        cd.extend(len);
        cd.extend(len);
        cd.extend((name.len() as u16).to_le_bytes());
        cd.extend([0; 12]);
        cd.extend(at.to_le_bytes());
        cd.extend(name.as_bytes());
    }
    let (cd_at, cd_len, n) = (out.len() as u32, cd.len() as u32, entries.len() as u16);
    out.extend(cd);
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0, 0, 0, 0]);
    out.extend(n.to_le_bytes());
    out.extend(n.to_le_bytes());
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_at.to_le_bytes());
    out.extend([0, 0]);
    out
}

#[test]
fn a_pickle_sharing_one_long_name_is_refused_quickly() {
    // One 4000-character key, stored once in the memo; dict level i+1 holds level i twice under
    // it, 24 levels deep: a pickle of a few KB whose flattened names would take terabytes.
    let key = "k".repeat(4000);
    let mut p = vec![0x80, 2, b'X'];
    p.extend((key.len() as u32).to_le_bytes());
    p.extend(key.as_bytes());
    p.extend(b"q\x00"); // memo 0 = the key
    p.extend(b"}(h\x00K\x01uq\x01"); // memo 1 = {key: 1}
    for level in 1..24u8 {
        p.extend([b'}', b'(', b'h', 0, b'h', level, b'h', 0, b'h', level, b'u', b'q', level + 1]);
    }
    p.push(b'.');
    let dir = tmp("pickle");
    let file = dir.join("shared.pt");
    std::fs::write(&file, zip(&[("archive/data.pkl", &p), ("archive/version", b"3\n")])).unwrap();
    assert!(std::fs::metadata(&file).unwrap().len() < 12_000);
    let t = Instant::now();
    let e = PtArchive::open(&file).unwrap_err().to_string();
    assert!(e.contains("MiB of names and strings") && e.contains("shared.pt"), "{e}");
    // A generous liveness bound, not a timing: spelling the names out would take hours.
    assert!(t.elapsed() < Duration::from_secs(120), "took {:?}", t.elapsed());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// JPEG pieces for hand-made progressive files: bits with byte stuffing.
struct Bits {
    out: Vec<u8>,
    acc: u32,
    n: u32,
}

impl Bits {
    fn put(&mut self, value: u32, len: u32) {
        for i in (0..len).rev() {
            self.acc = (self.acc << 1) | ((value >> i) & 1);
            self.n += 1;
            if self.n == 8 {
                self.out.push(self.acc as u8);
                if self.acc == 0xFF {
                    self.out.push(0);
                }
                self.acc = 0;
                self.n = 0;
            }
        }
    }
    fn finish(mut self) -> Vec<u8> {
        while self.n != 0 {
            self.put(1, 1);
        }
        self.out
    }
}

/// A progressive JPEG of `side`² pixels with these components (id, sampling factors) whose
/// `scans` AC scans of component `scanned` each end every block with end-of-band runs: an AC table
/// with the one symbol `eob` (EOBn, n = its high nibble), `runs` of them per scan.
fn progressive(side: u16, comps: &[(u8, u8)], scanned: u8, scans: usize, eob: u8, runs: usize) -> Vec<u8> {
    let mut b = vec![0xFF, 0xD8, 0xFF, 0xDB, 0x00, 0x43, 0x00];
    b.extend([1u8; 64]);
    b.extend([0xFF, 0xC2, 0x00, 8 + 3 * comps.len() as u8, 8]);
    b.extend(side.to_be_bytes());
    b.extend(side.to_be_bytes());
    b.push(comps.len() as u8);
    for &(id, hv) in comps {
        b.extend([id, hv, 0]);
    }
    b.extend([0xFF, 0xC4, 0x00, 0x14, 0x10, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, eob]);
    let r = u32::from(eob >> 4);
    for _ in 0..scans {
        b.extend([0xFF, 0xDA, 0x00, 0x08, 1, scanned, 0x00, 1, 63, 0]);
        let mut bits = Bits { out: Vec::new(), acc: 0, n: 0 };
        for _ in 0..runs {
            bits.put(0, 1); // the one code
            bits.put((1 << r) - 1, r); // the run's extra bits: as long as it gets
        }
        b.extend(bits.finish());
    }
    b.extend([0xFF, 0xD9]);
    b
}

#[test]
fn jpeg_scans_and_their_work_are_bounded() {
    // The hand-made file decodes (mid-gray) with a few scans, as libjpeg would.
    let gray = [(1, 0x11)];
    let ok = decode_rgb(&progressive(8, &gray, 1, 3, 0x00, 1), Limits::default()).unwrap();
    assert_eq!((ok.width, ok.height), (8, 8));
    // Thousands of scans: refused at the documented bound. (4:2:0 colour, every scan on Cb's one
    // block, so the work per block stays below its own bound.)
    let ycc = [(1, 0x22), (2, 0x11), (3, 0x11)];
    assert!(decode_rgb(&progressive(16, &ycc, 2, 400, 0x00, 1), Limits::default()).is_ok());
    let many = progressive(16, &ycc, 2, 2000, 0x00, 1);
    match decode_rgb(&many, Limits::default()) {
        Err(JpegError::Invalid(m)) => {
            assert!(m.contains(&format!("more than {} scans", limits::MAX_JPEG_SCANS)), "{m}")
        }
        other => panic!("{other:?}"),
    }
    // Fewer scans, each sweeping a 2048² frame (65536 blocks) with three end-of-band runs of
    // 32767 blocks, in 6 bytes: the work per block is bounded, not only the scan count.
    let sweep = progressive(2048, &gray, 1, 300, 0xE0, 3);
    assert!(sweep.len() < 8_000);
    let t = Instant::now();
    match decode_rgb(&sweep, Limits::default()) {
        Err(JpegError::Invalid(m)) => assert!(m.contains("more than 100 times over"), "{m}"),
        other => panic!("{other:?}"),
    }
    // A generous liveness bound, not a timing: the unbounded sweeps would take hours.
    assert!(t.elapsed() < Duration::from_secs(120), "took {:?}", t.elapsed());
    let e = Rgb8::decode(&many).unwrap_err().to_string();
    assert!(e.contains("scans"), "{e}");
}

#[test]
fn endless_image_paths_are_refused() {
    let e = Rgb8::open(Path::new("/dev/zero")).unwrap_err().to_string();
    assert!(e.contains("/dev/zero") && e.contains("not a regular file"), "{e}");
    let dir = tmp("fifo");
    let fifo = dir.join("camera.png");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success());
    if made {
        // Opening a FIFO for reading would wait for a writer forever: it is refused unopened.
        let e = Rgb8::open(&fifo).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
    }
    let e = Rgb8::open(&dir).unwrap_err().to_string();
    assert!(e.contains("a folder"), "{e}");
    // The cap itself: a regular file over the limit is refused by size, before it is read.
    let big = dir.join("big.bin");
    std::fs::File::create(&big).unwrap().set_len(1 << 20).unwrap();
    let e = files::read_capped(&big, 1000).unwrap_err().to_string();
    assert!(e.contains("over the limit of 1000 bytes"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Class 4: the paths a package names stay inside it, and are regular files.

fn write_safetensors(path: &Path, name: &str, values: &[f32]) {
    let spec = Spec { name: name.into(), shape: vec![values.len()], dtype: StoreDtype::F32 };
    let mut w = Writer::create(path, vec![spec], &[]).unwrap();
    w.write_next(values).unwrap();
    w.finish().unwrap();
}

fn index(dir: &Path, shards: &[&str]) {
    let map: serde_json::Map<String, serde_json::Value> =
        shards.iter().enumerate().map(|(i, s)| (format!("t{i}"), serde_json::json!(s))).collect();
    let json = serde_json::json!({"metadata": {}, "weight_map": map});
    std::fs::write(dir.join("model.safetensors.index.json"), json.to_string()).unwrap();
}

/// A temp folder holding an empty package folder and, beside it, a safetensors file outside the
/// package: (the temp folder, the package, the outside file).
fn package_beside_a_file(tag: &str) -> (PathBuf, PathBuf, PathBuf) {
    let root = tmp(tag);
    let (pkg, outside) = (root.join("pkg"), root.join("outside.safetensors"));
    std::fs::create_dir_all(&pkg).unwrap();
    write_safetensors(&outside, "secret", &[1.0]);
    (root, pkg, outside)
}

#[test]
fn shard_paths_stay_inside_the_package() {
    let (root, pkg, outside) = package_beside_a_file("shards");
    write_safetensors(&pkg.join("a.safetensors"), "t0", &[2.0]);
    index(&pkg, &["a.safetensors"]);
    assert_eq!(Checkpoint::open(&pkg).unwrap().names(), ["t0"]);
    let refused = |shard: &str, says: &str| {
        index(&pkg, &["a.safetensors", shard]);
        let e = Checkpoint::open(&pkg).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains(says) && e.contains("model.safetensors.index.json"), "{shard}: {e}");
    };
    refused("../outside.safetensors", "not a file inside the package");
    refused(outside.to_str().unwrap(), "not a file inside the package");
    refused("sub/../../outside.safetensors", "not a file inside the package");
    refused("missing.safetensors", "which is not in");
    // A symlink in the package that leads out of it.
    std::os::unix::fs::symlink(&outside, pkg.join("link.safetensors")).unwrap();
    refused("link.safetensors", "outside the package");
    // A named pipe: refused unopened (the loader used to wait on it forever).
    let fifo = pkg.join("pipe.safetensors");
    if std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success()) {
        refused("pipe.safetensors", "not a regular file");
    }
    // A folder.
    std::fs::create_dir(pkg.join("dir.safetensors")).unwrap();
    refused("dir.safetensors", "not a regular file");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_weight_files_stay_inside_the_package() {
    let (root, pkg, outside) = package_beside_a_file("weights-links");
    // model.safetensors: a symlink out of the folder is refused like a shard's.
    std::os::unix::fs::symlink(&outside, pkg.join("model.safetensors")).unwrap();
    let e = Checkpoint::open(&pkg).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("model.safetensors") && e.contains("outside the package"), "{e}");
    // policy.safetensors likewise, with the VLM's file in place.
    std::fs::remove_file(pkg.join("model.safetensors")).unwrap();
    write_safetensors(&pkg.join("model.safetensors"), "t0", &[2.0]);
    std::os::unix::fs::symlink(&outside, pkg.join("policy.safetensors")).unwrap();
    let e = worldtokens_loader::package::source_weights(&pkg).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("policy.safetensors") && e.contains("outside the package"), "{e}");
    // A link that stays inside is fine.
    std::fs::remove_file(pkg.join("policy.safetensors")).unwrap();
    write_safetensors(&pkg.join("heads.safetensors"), "h0", &[3.0]);
    std::os::unix::fs::symlink("heads.safetensors", pkg.join("policy.safetensors")).unwrap();
    let (_, policy) = worldtokens_loader::package::source_weights(&pkg).unwrap();
    assert_eq!(policy.names(), ["h0"]);
    std::fs::remove_dir_all(&root).unwrap();
}

/// A PNG of `width`×`height` RGB pixels whose data is a single empty deflate block: the header is
/// valid, the pixels are missing (a decoder that trusts the header allocates them first).
fn png_header_only(width: u32, height: u32) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        let body = [kind, data].concat();
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
        out
    };
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    png.extend(chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]));
    png.extend(chunk(b"IEND", &[]));
    png
}

#[test]
fn the_pixel_limit_is_checked_from_the_header_before_decoding() {
    // 5000 × 5000: each side within the 16384 limit, the pixels (25 M) over the 16.8 M one.
    let e = Rgb8::decode(&png_header_only(5000, 5000)).unwrap_err().to_string();
    assert!(e.contains("5000×5000") && e.contains("pixels in all"), "{e}");
    // The same file at an allowed size gets the decoder's own complaint (its pixels are missing).
    let e = Rgb8::decode(&png_header_only(64, 48)).unwrap_err().to_string();
    assert!(e.contains("cannot decode"), "{e}");
    // A JPEG frame header over the pixel limit is refused by the JPEG decoder likewise.
    let jpeg = progressive(4096, &[(1, 0x11)], 1, 1, 0, 0);
    let limits = Limits { max_side: 16384, max_pixels: 4095 * 4096, max_bytes: 1 << 40 };
    let r = decode_rgb(&jpeg, limits);
    assert!(matches!(&r, Err(JpegError::TooLarge(m)) if m.contains("4096×4096") && m.contains("in all")), "{r:?}");
}

#[test]
fn hugging_face_cache_snapshots_still_load() {
    // models--org--name/snapshots/<rev>/ holds symlinks into models--org--name/blobs/.
    let root = tmp("hf-cache");
    let repo = root.join("models--org--tiny");
    let (blobs, snap) = (repo.join("blobs"), repo.join("snapshots/abc123"));
    std::fs::create_dir_all(&blobs).unwrap();
    std::fs::create_dir_all(&snap).unwrap();
    write_safetensors(&blobs.join("0f1e2d"), "t0", &[3.0]);
    std::os::unix::fs::symlink("../../blobs/0f1e2d", snap.join("model-00001-of-00001.safetensors")).unwrap();
    index(&snap, &["model-00001-of-00001.safetensors"]);
    assert_eq!(Checkpoint::open(&snap).unwrap().names(), ["t0"]);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_statistics_file_stays_inside_the_package() {
    let root = tmp("stats-path");
    let pkg = root.join("pkg");
    std::fs::create_dir_all(&pkg).unwrap();
    std::fs::write(root.join("stats.json"), STATS).unwrap();
    for (stats, says) in [
        ("../stats.json", "not a file inside the package"),
        ("/etc/passwd", "not a file inside the package"),
        ("link.json", "outside the package"),
    ] {
        let policy = POLICY.replacen('{', &format!("{{\"action_normalization\": {{\"stats\": \"{stats}\"}}, "), 1);
        std::fs::write(pkg.join("policy_config.json"), policy).unwrap();
        if stats == "link.json" {
            std::os::unix::fs::symlink(root.join("stats.json"), pkg.join("link.json")).unwrap();
        }
        let e = worldtokens_loader::package::read_text_files(&pkg).unwrap_err().to_string();
        assert!(e.contains(says) && e.contains("action_normalization.stats"), "{stats}: {e}");
    }
    // The known text files must be regular files too (a FIFO would block the read).
    std::fs::remove_file(pkg.join("policy_config.json")).unwrap();
    if std::process::Command::new("mkfifo").arg(pkg.join("config.json")).status().is_ok_and(|s| s.success()) {
        let e = worldtokens_loader::package::read_text_files(&pkg).unwrap_err().to_string();
        assert!(e.contains("config.json") && e.contains("not a regular file"), "{e}");
    }
    std::fs::remove_dir_all(&root).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Class 5: silent fallbacks and loose cross-checks.

#[test]
fn a_named_statistics_file_must_exist() {
    // Named but absent: an error (the actions would silently stay normalized).
    let named = POLICY.replacen('{', r#"{"action_normalization": {"stats": "norm_stats.json"}, "#, 1);
    let e = refused(|f| set(f, "policy_config.json", named.clone()));
    assert!(e.contains("norm_stats.json") && e.contains("no such file"), "{e}");
    // Named and present: used.
    let c = configs(|f| {
        set(f, "policy_config.json", named.clone());
        f.iter_mut().find(|(n, _)| n == "dataset_statistics.json").unwrap().0 = "norm_stats.json".into();
    })
    .unwrap();
    assert!(c.statistics.is_some());
    // The default name, absent: allowed (the package notes it; see models/tests/bad_input.rs).
    let c = configs(|f| f.retain(|(n, _)| n != "dataset_statistics.json")).unwrap();
    assert!(c.statistics.is_none() && !c.policy.statistics_named);
}

#[test]
fn a_merge_size_that_disagrees_with_the_vision_tower_is_refused() {
    for (field, value) in [("merge_size", 4), ("patch_size", 14), ("temporal_patch_size", 1)] {
        let e = refused(|f| json_edit(f, "preprocessor_config.json", |v| v[field] = serde_json::json!(value)));
        assert!(e.contains("does not match config.json's vision tower"), "{field}: {e}");
    }
}

#[test]
fn statistics_with_minimums_above_maximums_are_refused() {
    let swapped = r#"{"d": {"action": {"min": [0, 1], "max": [1, -1]}}}"#;
    let e = ActionStatistics::parse(swapped, None, 2).unwrap_err().to_string();
    assert!(e.contains("`min` 1 is above `max` -1 in dimension 1"), "{e}");
    let q = r#"{"d": {"action": {"min": [0], "max": [1], "q01": [0.9], "q99": [0.1]}}}"#;
    let e = ActionStatistics::parse(q, None, 1).unwrap_err().to_string();
    assert!(e.contains("`q01` 0.9 is above `q99` 0.1"), "{e}");
    assert!(ActionStatistics::parse(r#"{"d": {"action": {"min": [1], "max": [1]}}}"#, None, 1).is_ok());
}

// ---------------------------------------------------------------------------------------------
// Class 6: files written never clobber the user's.

#[test]
fn the_writer_never_touches_an_existing_partial_file() {
    let dir = tmp("writer");
    let out = dir.join("policy.wt.safetensors");
    // The user's own files next to where the writer works.
    let theirs = dir.join("policy.wt.safetensors.partial");
    std::fs::write(&theirs, b"the user's notes").unwrap();
    write_safetensors(&out, "t", &[1.0, 2.0]);
    assert_eq!(std::fs::read(&theirs).unwrap(), b"the user's notes");
    // A failed write (a tensor missing) leaves nothing of its own and still not touches theirs.
    let failed = dir.join("failed.safetensors");
    let spec = Spec { name: "t".into(), shape: vec![2], dtype: StoreDtype::F32 };
    std::fs::write(dir.join("failed.safetensors.partial"), b"mine too").unwrap();
    let w = Writer::create(&failed, vec![spec.clone()], &[]).unwrap();
    assert!(w.finish().is_err());
    assert!(!failed.exists());
    assert_eq!(std::fs::read(dir.join("failed.safetensors.partial")).unwrap(), b"mine too");
    // The destination itself is never replaced.
    let e = Writer::create(&out, vec![spec], &[]).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("already exists"), "{e}");
    let mut names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["failed.safetensors.partial", "policy.wt.safetensors", "policy.wt.safetensors.partial"]);
    // Temporary files are unique and never reuse an existing name.
    let (a, _) = files::TempFile::beside(&out).unwrap();
    let (b, _) = files::TempFile::beside(&out).unwrap();
    assert_ne!(a.path(), b.path());
    assert!(a.path().file_name().unwrap().to_string_lossy().starts_with(".policy.wt.safetensors.wt-partial-"));
    drop((a, b));
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 3, "dropped temporary files are removed");
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Non-finite weights: the one scan, and source checkpoints refusing them at load.

#[test]
fn non_finite_values_are_found_in_every_float_dtype() {
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let mut big = vec![0.5f32; 10_000];
    assert_eq!(first_non_finite(FileDtype::F32, &f32s(&big)), None);
    big[9_001] = f32::INFINITY;
    assert_eq!(first_non_finite(FileDtype::F32, &f32s(&big)), Some(9_001));
    big[5] = f32::NAN;
    assert_eq!(first_non_finite(FileDtype::F32, &f32s(&big)), Some(5));
    let f64s: Vec<u8> = [1.0f64, f64::NEG_INFINITY].iter().flat_map(|x| x.to_le_bytes()).collect();
    assert_eq!(first_non_finite(FileDtype::F64, &f64s), Some(1));
    let f16s: Vec<u8> =
        [1.0f32, 65504.0, f32::NAN].iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect();
    assert_eq!(first_non_finite(FileDtype::F16, &f16s), Some(2));
    let bf16s: Vec<u8> =
        [3.0e38f32, -f32::INFINITY].iter().flat_map(|&x| half::bf16::from_f32(x).to_le_bytes()).collect();
    assert_eq!(first_non_finite(FileDtype::BF16, &bf16s), Some(1));
    assert_eq!(first_non_finite(FileDtype::I64, &[0xFF; 16]), None);
}

#[test]
fn checked_checkpoints_refuse_non_finite_tensors_by_key_and_element() {
    let dir = tmp("finite");
    let file = dir.join("w.safetensors");
    write_safetensors(&file, "layer.weight", &[1.0, 2.0, f32::NAN, 4.0]);
    let mut ck = Checkpoint::open(&file).unwrap();
    assert!(ck.require("layer.weight", &[4]).is_ok(), "unchecked checkpoints (converted files) read as they are");
    ck.check_finite();
    let e = ck.require("layer.weight", &[4]).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("`layer.weight`") && e.contains("at element 2") && e.contains("w.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
