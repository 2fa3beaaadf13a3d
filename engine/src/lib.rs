//! worldtokens-engine: the GPU runtime (adapter selection, tensors, cached pipelines, recorded
//! graphs replayed in one submit, GPU timing) and the library of WGSL kernels the policy runs on.

pub mod choices;
mod counters;
pub mod device;
pub mod engine;
pub mod error;
pub mod graph;
mod health;
pub mod kernels;
mod pipelines;
pub mod probe;
pub mod quant;
#[cfg(feature = "testing")]
pub mod reference;
pub mod rng;
pub mod shader;
pub mod tensor;
mod transfer;
pub mod tuner;
pub mod tuning;

pub use choices::TuningReport;
pub use device::{DeviceOptions, Gpu};
pub use engine::{CounterSnapshot, Engine};
pub use error::{Error, Result};
pub use graph::{Graph, GraphStats, Recorder, RunReport, View};
pub use quant::Quantized;
pub use shader::KernelKey;
pub use tensor::{DType, F16Range, Tensor};
pub use transfer::WeightRows;
pub use tuning::{Autotune, Caps, GemmChoice, ParamsBinding, Tuning};
pub use wgpu;
