//! Fuzz targets for everything the loader reads from outside, as plain entry points
//! (`fuzz_<target>(data: &[u8])`: whatever the bytes, each returns — an error is fine — and never
//! panics, hangs or allocates out of proportion), driven on stable Rust by
//! `worldtokens_test_support::fuzz::drive`: the committed corpus `tests/fixtures/fuzz/<target>/`
//! replayed, then a seeded mutation loop (`FUZZ_CASES`, default 1500; `FUZZ_SEED`).
//!
//! Longer runs: `FUZZ_CASES=60000 cargo test --release -p worldtokens-loader --test fuzz -- --nocapture`
//! (docs/RELIABILITY.md has the numbers of the runs made). The prompt target is in
//! models/tests/fuzz.rs (it needs the models crate).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use worldtokens_test_support::fuzz::{corpus_dir, drive};

/// Drive a target, then remove this thread's scratch folder.
fn run(target: &str, f: fn(&[u8])) {
    drive(target, f);
    let _ = std::fs::remove_dir_all(scratch());
}
use worldtokens_loader::checkpoint::first_non_finite;
use worldtokens_loader::package::{embedded_files, Configs};
use worldtokens_loader::{
    ActionStatistics, Checkpoint, PolicyConfig, PreprocessConfig, PtArchive, Qwen3VlConfig, Rgb8, Tokenizer,
};

/// A scratch folder for targets that read files (one per thread of the test binary).
fn scratch() -> PathBuf {
    let name = format!("wt-fuzz-{}-{:?}", std::process::id(), std::thread::current().id());
    let d = std::env::temp_dir().join(name.replace(['(', ')'], ""));
    std::fs::create_dir_all(&d).unwrap();
    d
}

// ---------------------------------------------------------------------------------------------
// The targets.

/// A safetensors file: open (header, offsets), list, read every tensor's values and scan them.
pub fn fuzz_safetensors(data: &[u8]) {
    let dir = scratch();
    let file = dir.join("x.safetensors");
    std::fs::write(&file, data).unwrap();
    if let Ok(mut ck) = Checkpoint::open(&file) {
        ck.check_finite();
        let _ = embedded_files(&ck);
        for name in ck.names() {
            let t = ck.get(name).unwrap();
            let _ = first_non_finite(t.dtype, t.bytes);
            let _ = ck.require(name, t.shape);
            if t.bytes.len() <= 1 << 24 {
                let _ = t.to_f32();
            }
        }
    }
}

fn valid_shard() -> &'static [u8] {
    static SHARD: OnceLock<Vec<u8>> = OnceLock::new();
    SHARD.get_or_init(|| std::fs::read(corpus_dir("safetensors").join("plain.safetensors")).unwrap())
}

/// A sharded folder: `model.safetensors.index.json` is the input; two valid shards lie beside it.
pub fn fuzz_shard_index(data: &[u8]) {
    let dir = scratch().join("sharded");
    std::fs::create_dir_all(&dir).unwrap();
    for shard in ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"] {
        if !dir.join(shard).exists() {
            std::fs::write(dir.join(shard), valid_shard()).unwrap();
        }
    }
    std::fs::write(dir.join("model.safetensors.index.json"), data).unwrap();
    let _ = Checkpoint::open(&dir);
}

fn corpus_text(target: &str, name: &str) -> String {
    std::fs::read_to_string(corpus_dir(target).join(name)).unwrap()
}

/// The JSON configs: each parser on the text, and now and then the whole package's config set
/// with the text standing in for each file in turn.
pub fn fuzz_configs(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let _ = Qwen3VlConfig::parse(&text);
    let _ = PreprocessConfig::parse(&text);
    if let Ok(p) = PolicyConfig::parse(&text) {
        let _ = p.prompt_for("pick up the cup");
    }
    for dim in [1, 7] {
        if let Ok(s) = ActionStatistics::parse(&text, None, dim) {
            let mut a = vec![0.5; 3 * dim];
            s.unnormalize(worldtokens_loader::NormMode::MinMax, &mut a);
        }
        let _ = ActionStatistics::parse(&text, Some("tiny"), dim);
    }
    // The whole set (the tokenizer parse makes this the costly part): once in 16 inputs.
    if data.len().is_multiple_of(16) {
        static TOKENIZER: OnceLock<String> = OnceLock::new();
        let tok = TOKENIZER.get_or_init(|| {
            std::fs::read_to_string(
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/qwen3vl/tiny-a/tokenizer.json"),
            )
            .unwrap()
        });
        let names = ["config.json", "preprocessor_config.json", "policy_config.json", "dataset_statistics.json"];
        let slot = data.len() / 16 % names.len();
        let files: Vec<(String, String)> = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.to_string(), if i == slot { text.to_string() } else { corpus_text("configs", n) }))
            .chain([("tokenizer.json".to_string(), tok.clone())])
            .collect();
        let _ = Configs::parse("fuzz", files);
    }
}

/// A tokenizer.json, and text through it.
pub fn fuzz_tokenizer(data: &[u8]) {
    if let Ok(t) = Tokenizer::parse(&String::from_utf8_lossy(data)) {
        let _ = t.encode("ab abc <|im_start|> c\u{e9}");
        let _ = t.token_id("<|im_start|>");
        let _ = t.vocab_size();
    }
}

/// A `.pt` archive: open (zip, pickle), and every tensor's bytes up to 16 MiB (larger gathers are
/// the caller's to refuse, as PtArchive::data documents).
pub fn fuzz_pt(data: &[u8]) {
    let file = scratch().join("x.pt");
    std::fs::write(&file, data).unwrap();
    if let Ok(a) = PtArchive::open(&file) {
        for t in a.tensors() {
            if t.nbytes() <= 1 << 24 {
                let _ = a.data(t);
            }
        }
        let _ = a.other_entries();
    }
}

/// PNG and JPEG bytes, and the decoded image through the default preprocessing.
pub fn fuzz_image(data: &[u8]) {
    if let Ok(img) = Rgb8::decode(data) {
        assert_eq!(img.data.len(), img.width * img.height * 3);
        if img.width * img.height <= 1 << 16 {
            let _ = PreprocessConfig::default().patches(&img);
        }
    }
}

/// Preprocessing from arbitrary sizes: a processor config and an image size from the bytes (any
/// u32 side), the grid for that size, and the patches of a small image of it.
pub fn fuzz_preprocess(data: &[u8]) {
    let mut b = data.iter().copied().chain(std::iter::repeat(0));
    let mut u16_ = || u16::from_le_bytes([b.next().unwrap(), b.next().unwrap()]) as usize;
    let (w, h, patch, merge) = (u16_(), u16_(), u16_() % 80, u16_() % 10);
    let (min, max) = (u16_() << (u16_() % 24), u16_() << (u16_() % 24));
    let json = format!(
        r#"{{"patch_size": {patch}, "merge_size": {merge}, "temporal_patch_size": 2, "min_pixels": {min}, "max_pixels": {max}}}"#
    );
    let Ok(cfg) = PreprocessConfig::parse(&json) else { return };
    let wide = (w as u32 | (u16_() as u32) << 16) as usize;
    let _ = cfg.grid(wide, h);
    let _ = cfg.grid(w, wide);
    if let Ok(g) = cfg.grid(w, h) {
        let (gw, gh) = (g[2] * cfg.patch_size, g[1] * cfg.patch_size);
        if w > 0 && h > 0 && w * h <= 1 << 14 && gw * gh <= 1 << 18 {
            let img = Rgb8::new(w, h, (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect()).unwrap();
            let p = cfg.patches(&img).unwrap();
            assert_eq!(p.grid_thw, g, "grid() and patches() disagree for {w}×{h} under {json}");
            assert_eq!(p.values.len(), p.rows() * cfg.patch_dim());
        }
    }
}

#[test]
fn fuzz_safetensors_header() {
    run("safetensors", fuzz_safetensors);
}

#[test]
fn fuzz_shard_index_json() {
    run("shard_index", fuzz_shard_index);
}

#[test]
fn fuzz_json_configs() {
    run("configs", fuzz_configs);
}

#[test]
fn fuzz_tokenizer_json() {
    run("tokenizer", fuzz_tokenizer);
}

#[test]
fn fuzz_pt_reader() {
    run("pt", fuzz_pt);
}

#[test]
fn fuzz_png_and_jpeg_decoding() {
    run("image", fuzz_image);
}

#[test]
fn fuzz_preprocessing_sizes() {
    run("preprocess", fuzz_preprocess);
}
