//! Fuzz target for the prompt path on arbitrary UTF-8 (the loader's targets and the driver are in
//! loader/tests/fuzz.rs; this one needs the models crate): image grids and an instruction from the
//! bytes, through the prompt, its position ids and the MRoPE tables, with tiny-a's tokenizer and
//! config. Whatever the text, the result is a prompt whose image tokens are where the grids say,
//! or an error — never a panic or a hang. Corpus: tests/fixtures/fuzz/prompt/.

use std::sync::OnceLock;
use worldtokens_loader::{Qwen3VlConfig, Tokenizer};
use worldtokens_models::qwen3vl::{positions, prompt};
use worldtokens_test_support::fixture;
use worldtokens_test_support::fuzz::drive;

fn tiny_a() -> &'static (Tokenizer, Qwen3VlConfig) {
    static T: OnceLock<(Tokenizer, Qwen3VlConfig)> = OnceLock::new();
    T.get_or_init(|| {
        let dir = fixture("qwen3vl/tiny-a");
        (Tokenizer::open(&dir).unwrap(), Qwen3VlConfig::open(&dir).unwrap())
    })
}

pub fn fuzz_prompt(data: &[u8]) {
    let (tok, cfg) = tiny_a();
    // Up to three views with grids from the first bytes (sides 0 to 15 patches, merge 2).
    let views = data.first().map_or(0, |b| (b % 4) as usize);
    let grids: Vec<[usize; 3]> = (0..views)
        .map(|i| {
            [
                1,
                data.get(1 + 2 * i).map_or(2, |b| (b % 16) as usize),
                data.get(2 + 2 * i).map_or(2, |b| (b % 16) as usize),
            ]
        })
        .collect();
    let instruction = String::from_utf8_lossy(data.get(1 + 2 * views..).unwrap_or(&[]));
    let Ok(p) = prompt::build(tok, cfg, &grids, &instruction) else { return };
    for &at in &p.image_positions {
        assert_eq!(p.input_ids[at], cfg.image_token_id);
    }
    if let Ok(pos) = positions::position_ids(&p.input_ids, cfg.image_token_id, &grids, cfg.vision.spatial_merge_size) {
        assert!(pos.iter().all(|axis| axis.len() == p.input_ids.len()));
        let (cos, sin) = positions::mrope_tables(&pos, &cfg.text);
        assert_eq!(cos.len(), sin.len());
    }
}

#[test]
fn fuzz_prompt_on_arbitrary_utf8() {
    drive("prompt", fuzz_prompt);
}
