//! Moving checkpoint tensors onto the GPU: matrices in the storage dtype the user chose, vectors
//! (norm weights, biases) in f32.

use crate::error::Result;
use worldtokens_engine::{DType, Engine, Tensor};
use worldtokens_loader::{FileDtype, Scope};

/// A linear layer's weight `(out, in)` (any leading shape is flattened to `in`) in `dtype`.
pub fn matrix(e: &Engine, s: &Scope, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
    let t = s.expect(name, shape)?;
    let rows = shape[0];
    let cols: usize = shape[1..].iter().product();
    let stored = match t.dtype {
        FileDtype::F32 => Some(DType::F32),
        FileDtype::F16 => Some(DType::F16),
        FileDtype::BF16 => Some(DType::BF16),
        _ => None,
    };
    if stored == Some(dtype) {
        // Already in the storage dtype (a converted file, or a bf16 checkpoint run in bf16).
        return Ok(e.upload_weight_bytes(&s.key(name), &[rows, cols], dtype, t.bytes)?);
    }
    Ok(e.upload_weight(&s.key(name), &[rows, cols], dtype, &t.to_f32()?)?)
}

/// A vector (norm weight, bias) in f32.
pub fn vector(e: &Engine, s: &Scope, name: &str, len: usize) -> Result<Tensor> {
    let t = s.expect(name, &[len])?;
    Ok(e.upload(&s.key(name), &[len], &t.to_f32()?)?)
}

/// A linear layer: weight and optional bias.
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn load(e: &Engine, s: &Scope, out: usize, inp: &[usize], bias: bool, dtype: DType) -> Result<Linear> {
        let mut shape = vec![out];
        shape.extend_from_slice(inp);
        Ok(Linear {
            weight: matrix(e, s, "weight", &shape, dtype)?,
            bias: if bias { Some(vector(e, s, "bias", out)?) } else { None },
        })
    }
}

/// A LayerNorm's weight and bias.
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LayerNorm {
    pub fn load(e: &Engine, s: &Scope, len: usize) -> Result<LayerNorm> {
        Ok(LayerNorm { weight: vector(e, s, "weight", len)?, bias: vector(e, s, "bias", len)? })
    }
}
