//! The checkpoint's `tokenizer.json`, through Hugging Face's own `tokenizers` crate (pure-Rust
//! regex backend). Special tokens written in the text (`<|im_start|>`, `<|image_pad|>`, …) are
//! recognized; nothing is added around the text.

use crate::error::{LoadError, Result};
use std::path::Path;

pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    /// The longest token's text in the vocabulary, in bytes (see [`Tokenizer::max_token_bytes`]).
    max_token_bytes: usize,
}

impl Tokenizer {
    /// Load `tokenizer.json` from a checkpoint folder (or the file itself).
    pub fn open(path: &Path) -> Result<Tokenizer> {
        let file = if path.is_dir() { path.join("tokenizer.json") } else { path.to_path_buf() };
        if !file.is_file() {
            return Err(LoadError::Tokenizer(format!(
                "{} not found; a checkpoint needs its tokenizer.json (the Qwen tokenizer)",
                file.display()
            )));
        }
        let text = crate::files::read_text(&file, crate::limits::MAX_TEXT_FILE_BYTES)
            .map_err(|e| LoadError::Tokenizer(format!("cannot read {}: {e}", file.display())))?;
        Tokenizer::parse(&text).map_err(|e| match e {
            LoadError::Tokenizer(m) => LoadError::Tokenizer(format!("{}: {m}", file.display())),
            other => other,
        })
    }

    /// A tokenizer from the text of a `tokenizer.json` (e.g. embedded in a converted policy).
    ///
    /// The text is checked to be JSON first: `tokenizers` 0.22 panics (an `expect` in its decoder
    /// deserializer) on a syntax error inside the `decoder` object, which fuzzing found; any other
    /// panic inside the crate is caught and reported as an error too.
    pub fn parse(json: &str) -> Result<Tokenizer> {
        let bad = |e: String| LoadError::Tokenizer(format!("not a valid tokenizer.json ({e})"));
        serde_json::from_str::<serde::de::IgnoredAny>(json).map_err(|e| bad(e.to_string()))?;
        let parsed = std::panic::catch_unwind(|| json.parse::<tokenizers::Tokenizer>())
            .map_err(|_| bad("the tokenizers crate failed on it".into()))?;
        let inner = parsed.map_err(|e| bad(e.to_string()))?;
        let max_token_bytes = inner.get_vocab(true).keys().map(String::len).max().unwrap_or(1).max(1);
        Ok(Tokenizer { inner, max_token_bytes })
    }

    /// Token ids of `text`, special tokens included where they are written.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let fail = |e: String| LoadError::Tokenizer(format!("cannot tokenize: {e}"));
        let enc = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.inner.encode(text, false)))
            .map_err(|_| fail("the tokenizers crate failed on this text".into()))?
            .map_err(|e| fail(e.to_string()))?;
        Ok(enc.get_ids().to_vec())
    }

    /// The id of a token (e.g. a special token), if the vocabulary has it.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// The most bytes of text one token can stand for: its vocabulary entry's length in bytes
    /// (a byte-level BPE writes each byte as one character of at most 2 bytes, so this is an
    /// upper bound). A text of B bytes needs at least B / this many tokens (normalization aside),
    /// which bounds what is worth tokenizing before a length limit applies.
    pub fn max_token_bytes(&self) -> usize {
        self.max_token_bytes
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}
