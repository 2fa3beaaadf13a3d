//! Which weight matrices a quantized policy holds as integers: one rule, shared by `convert`
//! (which writes them) and the loader (which must build each fused layer's buffer in the format
//! its parts were written in before reading any of them).
//!
//! A matrix is quantized unless
//! * it is not two-dimensional (the vision patch embedding, a convolution, stays in 16 bits),
//! * an int4 group does not divide its input features (int8 has no groups),
//! * or its key matches a keep pattern (`*` any run of characters, `?` one).
//!
//! Layers fused into one buffer (q | k | v, gate | up, the blocks' stacked K/V) are decided by the
//! buffer's label (`….{q_proj,k_proj,v_proj}.weight`, `blocks.cross_attn.kv.weight`), so all their
//! parts share a format: a pattern matching the label, or one of the parts a `{…}` label lists,
//! keeps them all. The blocks' stacked K/V are kept by their label only; `convert` refuses a pattern
//! that names such a part and not its buffer, rather than quantize what was asked to be kept.
//! Vectors (norms, biases), learned tables and the token embedding are never matrices here.

use crate::error::{ModelError, Result};
use worldtokens_engine::DType;
use worldtokens_loader::package::{QUANT_KEEP_KEY, QUANT_KEY};
use worldtokens_loader::Checkpoint;

/// A quantization plan: the integer format and the matrices kept out of it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Quantization {
    pub format: DType,
    pub keep: Vec<String>,
}

impl Quantization {
    /// A plan for `format` (int8 or int4-gG) keeping the matrices that match `keep`.
    pub fn new(format: DType, keep: Vec<String>) -> Result<Quantization> {
        if !format.is_quantized() {
            return Err(ModelError::Input(format!(
                "{} is not a quantized format; use int8, int4 or int4-g32/-g64/-g128",
                format.name()
            )));
        }
        Ok(Quantization { format, keep })
    }

    /// The plan a converted file was written with (its metadata), if it is quantized.
    pub fn of_checkpoint(ck: &Checkpoint) -> Result<Option<Quantization>> {
        let Some(name) = ck.metadata(QUANT_KEY) else { return Ok(None) };
        let bad = |why: String| ModelError::Input(format!("metadata `{QUANT_KEY}` = `{name}`: {why}"));
        let format = DType::parse(name).map_err(|e| bad(e.to_string()))?;
        let keep = match ck.metadata(QUANT_KEEP_KEY) {
            None => Vec::new(),
            Some(list) => serde_json::from_str::<Vec<String>>(list).map_err(|e| {
                ModelError::Input(format!("metadata `{QUANT_KEEP_KEY}` is not a JSON list of patterns: {e}"))
            })?,
        };
        Quantization::new(format, keep).map(Some).map_err(|e| bad(e.to_string()))
    }

    /// The metadata that records this plan in a converted file.
    pub fn metadata(&self) -> Vec<(String, String)> {
        let keep = serde_json::to_string(&self.keep).expect("strings serialize");
        vec![(QUANT_KEY.into(), self.format.name().into()), (QUANT_KEEP_KEY.into(), keep)]
    }

    /// The format of the matrix (or fused buffer) `key` of `shape` (out, in…): the plan's, or
    /// `None` where it stays in 16 bits, with [`Self::kept_because`] saying why.
    pub fn format_of(&self, key: &str, shape: &[usize]) -> Option<DType> {
        self.kept_because(key, shape).is_none().then_some(self.format)
    }

    /// Why the matrix `key` of `shape` is not quantized, if it is not.
    pub fn kept_because(&self, key: &str, shape: &[usize]) -> Option<String> {
        if shape.len() != 2 {
            return Some(format!("{}-D (a convolution's kernel)", shape.len()));
        }
        if let DType::Int4 { group } = self.format {
            if !shape[1].is_multiple_of(group as usize) {
                return Some(format!("its {} inputs are not a whole number of groups of {group}", shape[1]));
            }
        }
        let names = expand(key);
        self.keep.iter().find(|p| names.iter().any(|n| glob(p, n))).map(|p| format!("--keep {p}"))
    }

    /// The first keep pattern that matches `key` itself (a part of a fused buffer), if any.
    pub fn keep_matching(&self, key: &str) -> Option<&str> {
        self.keep.iter().find(|p| glob(p, key)).map(String::as_str)
    }
}

/// The names a key stands for: itself, and for a fused buffer's label `a.{x,y}.b` also each
/// part's `a.x.b`, `a.y.b`.
fn expand(key: &str) -> Vec<String> {
    let mut names = vec![key.to_string()];
    if let (Some(open), Some(close)) = (key.find('{'), key.find('}')) {
        if open < close {
            let (head, tail) = (&key[..open], &key[close + 1..]);
            names.extend(key[open + 1..close].split(',').map(|part| format!("{head}{part}{tail}")));
        }
    }
    names
}

/// Whether `text` matches `pattern`: `*` any run of characters (none included), `?` any one.
pub fn glob(pattern: &str, text: &str) -> bool {
    let (p, t): (Vec<char>, Vec<char>) = (pattern.chars().collect(), text.chars().collect());
    // The classic linear matcher: on a mismatch, retry from the last star one character later.
    let (mut pi, mut ti, mut star, mut mark) = (0, 0, None, 0);
    while ti < t.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == t[ti]) {
            pi += 1;
            ti += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ti;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ti = mark;
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == '*')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_match_whole_keys() {
        assert!(glob("action_model.*", "action_model.transformer_blocks.0.ff.net.2.weight"));
        assert!(!glob("*.q_proj*", "m.layers.0.self_attn.{q_proj,k_proj,v_proj}.weight"));
        assert!(glob("*q_proj*", "m.layers.0.self_attn.{q_proj,k_proj,v_proj}.weight"));
        assert!(glob("a?c", "abc") && !glob("a?c", "abbc"));
        assert!(glob("*", "") && glob("**x*", "yyx") && !glob("x*", "yx"));
        assert!(!glob("action_model.", "action_model.x"));
    }

    #[test]
    fn the_rule_keeps_convolutions_ragged_groups_and_patterns() {
        let q = Quantization::new(DType::Int4 { group: 64 }, vec!["action_model.*".into()]).unwrap();
        assert_eq!(q.format_of("model.x.weight", &[10, 128]), Some(DType::Int4 { group: 64 }));
        assert!(q.kept_because("model.x.weight", &[10, 96]).unwrap().contains("groups of 64"));
        assert!(q.kept_because("model.visual.patch_embed.proj.weight", &[10, 3, 2, 16, 16]).is_some());
        assert!(q.kept_because("action_model.a.weight", &[10, 128]).unwrap().contains("--keep"));
        // A pattern naming one part of a fused buffer keeps the buffer.
        let k = Quantization::new(DType::Int8, vec!["*.k_proj.weight".into()]).unwrap();
        assert!(k.kept_because("m.attn.{q_proj,k_proj,v_proj}.weight", &[10, 8]).is_some());
        assert!(k.kept_because("m.attn.{q_proj,v_proj}.weight", &[10, 8]).is_none());
        let i8 = Quantization::new(DType::Int8, vec![]).unwrap();
        assert_eq!(i8.format_of("model.x.weight", &[10, 7]), Some(DType::Int8));
        assert!(Quantization::new(DType::BF16, vec![]).is_err());
    }
}
