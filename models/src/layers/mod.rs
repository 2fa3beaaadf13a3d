//! The building blocks the models are composed of. Each is a struct built from a [`Weights`]
//! scope (so the same constructor loads the layer or declares its tensors) with a `record`
//! method that appends its kernels to a graph, in the spirit of candle's `new` + `forward`.

mod attention;
mod linear;
mod mlp;
mod norm;
pub mod quantization;
pub mod weights;

pub use attention::{AttentionScratch, BatchRanges, Heads, Keys, MultiHeadAttention};
pub use linear::{Input, Linear, Stack};
pub use mlp::{Mlp, SwiGlu};
pub use norm::{AdaLayerNorm, LayerNorm, ModulationOrder, RmsNorm};
pub use quantization::Quantization;
pub use weights::{Declared, HostTensor, Live, Load, Manifest, Mode, Placement, Spec, WeightSpec, Weights};
