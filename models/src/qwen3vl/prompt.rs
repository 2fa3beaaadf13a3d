//! The Qwen3-VL Instruct prompt (docs/REFERENCE.md §4.1–§4.2): one user turn holding one
//! `<|vision_start|><|image_pad|><|vision_end|>` block per view in camera order, then the
//! instruction, then the generation prompt; no system message. Each `<|image_pad|>` is expanded to
//! one token per merged patch, as the processor does.

use crate::error::{ModelError, Result};
use worldtokens_loader::{Qwen3VlConfig, Tokenizer};

/// The token ids of one observation's prompt and where its image tokens are.
#[derive(Clone, Debug, PartialEq)]
pub struct Prompt {
    pub input_ids: Vec<u32>,
    /// Positions of the image tokens, in order (row i receives image-embedding row i).
    pub image_positions: Vec<usize>,
}

/// The prompt text before pad expansion.
pub fn prompt_text(views: usize, instruction: &str) -> String {
    let mut s = String::from("<|im_start|>user\n");
    for _ in 0..views {
        s.push_str("<|vision_start|><|image_pad|><|vision_end|>");
    }
    s.push_str(instruction);
    s.push_str("<|im_end|>\n<|im_start|>assistant\n");
    s
}

/// Tokenize the prompt for images of these patch grids.
pub fn build(tok: &Tokenizer, cfg: &Qwen3VlConfig, grids: &[[usize; 3]], instruction: &str) -> Result<Prompt> {
    let pad = cfg.image_token_id;
    match tok.token_id("<|image_pad|>") {
        Some(id) if id == pad => {}
        other => {
            return Err(ModelError::Input(format!(
                "the tokenizer's <|image_pad|> is {other:?} but config.json says image_token_id = {pad}; \
                 the tokenizer does not belong to this checkpoint"
            )))
        }
    }
    let ids = tok.encode(&prompt_text(grids.len(), instruction))?;
    let m2 = cfg.vision.spatial_merge_size * cfg.vision.spatial_merge_size;
    let mut input_ids =
        Vec::with_capacity(ids.len() + grids.iter().map(|g| g.iter().product::<usize>() / m2).sum::<usize>());
    let mut image_positions = Vec::new();
    let mut image = 0;
    for id in ids {
        if id != pad {
            input_ids.push(id);
            continue;
        }
        let g = grids.get(image).ok_or_else(|| {
            ModelError::Input("the instruction contains <|image_pad|>; remove special tokens from it".into())
        })?;
        for _ in 0..g.iter().product::<usize>() / m2 {
            image_positions.push(input_ids.len());
            input_ids.push(pad);
        }
        image += 1;
    }
    if image != grids.len() {
        return Err(ModelError::Input(format!("{} images but {image} image blocks in the prompt", grids.len())));
    }
    Ok(Prompt { input_ids, image_positions })
}
