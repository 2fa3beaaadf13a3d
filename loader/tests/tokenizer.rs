//! The tokenizer against the reference (tests/fixtures/generate_tokenizer.py): real instructions
//! through a committed real-format Qwen tokenizer over the first 2048 ranks of the Qwen
//! vocabulary, and (an ignored test that .ci/run runs, with `WORLDTOKENS_QWEN_TOKENIZER` set)
//! through the full converted one, whose ids the generator checked against tiktoken.

use std::path::PathBuf;
use worldtokens_loader::Tokenizer;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tokenizer")
}

fn expected() -> (Vec<String>, Vec<Vec<u32>>, Vec<Vec<u32>>) {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let ids = |k: &str| -> Vec<Vec<u32>> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect())
            .collect()
    };
    let texts = v["texts"].as_array().unwrap().iter().map(|t| t.as_str().unwrap().to_string()).collect();
    (texts, ids("full"), ids("small"))
}

#[test]
fn small_real_format_tokenizer_matches() {
    let tok = Tokenizer::open(&fixtures().join("qwen-2048")).unwrap();
    let (texts, _, small) = expected();
    for (t, want) in texts.iter().zip(&small) {
        assert_eq!(&tok.encode(t).unwrap(), want, "{t:?}");
    }
    // Special tokens written in the text are single ids, placed right after the 2048 ranks.
    assert_eq!(tok.token_id("<|image_pad|>"), Some(2048 + 12));
    let ids = tok.encode("<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>").unwrap();
    assert_eq!(ids[0], 2048 + 1);
    assert_eq!(&ids[ids.len() - 3..], &[2048 + 9, 2048 + 12, 2048 + 10]);
}

/// Needs the full converted tokenizer (7 MB, not committed): .ci/run builds it with
/// `generate_tokenizer.py --full-out FILE --check`, sets `WORLDTOKENS_QWEN_TOKENIZER=FILE` and runs
/// this test with `--ignored`.
#[test]
#[ignore = "needs WORLDTOKENS_QWEN_TOKENIZER (the full Qwen tokenizer .ci/run builds); .ci/run runs it"]
fn full_qwen_tokenizer_matches() {
    let path = std::env::var("WORLDTOKENS_QWEN_TOKENIZER").expect(
        "set WORLDTOKENS_QWEN_TOKENIZER to the full tokenizer.json from \
         `tests/fixtures/generate_tokenizer.py --full-out FILE` (what .ci/run does)",
    );
    let tok = Tokenizer::open(&PathBuf::from(path)).unwrap();
    let (texts, full, _) = expected();
    for (t, want) in texts.iter().zip(&full) {
        assert_eq!(&tok.encode(t).unwrap(), want, "{t:?}");
    }
    assert_eq!(tok.encode("Hello world").unwrap(), [9707, 1879]);
    for (tokn, id) in
        [("<|im_start|>", 151644), ("<|vision_start|>", 151652), ("<|image_pad|>", 151655), ("</think>", 151668)]
    {
        assert_eq!(tok.token_id(tokn), Some(id), "{tokn}");
    }
    assert_eq!(tok.encode("<|im_start|>user\n").unwrap(), [151644, 872, 198]);
    assert_eq!(tok.encode("<|im_end|>\n<|im_start|>assistant\n").unwrap(), [151645, 198, 151644, 77091, 198]);
}

#[test]
fn missing_or_corrupt_tokenizer_is_explained() {
    let e = Tokenizer::open(&fixtures().join("nowhere")).err().unwrap().to_string();
    assert!(e.contains("tokenizer.json") && e.contains("not found"), "{e}");
    let bad = std::env::temp_dir().join(format!("wt-bad-tokenizer-{}.json", std::process::id()));
    std::fs::write(&bad, "{\"model\": 3}").unwrap();
    let e = Tokenizer::open(&bad).err().unwrap().to_string();
    assert!(e.contains("not a valid tokenizer.json"), "{e}");
}
