//! worldtokens-engine: the GPU runtime (adapter selection, tensors, cached pipelines, recorded
//! graphs replayed in one submit, GPU timing) and the library of WGSL kernels the policy runs on.

pub mod choices;
pub mod device;
pub mod engine;
pub mod error;
pub mod graph;
pub mod kernels;
pub mod probe;
pub mod reference;
pub mod rng;
pub mod shader;
pub mod tensor;
pub mod tuner;
pub mod tuning;

pub use choices::TuningReport;
pub use device::{DeviceOptions, Gpu};
pub use engine::{CounterSnapshot, Engine, WeightRows};
pub use error::{Error, Result};
pub use graph::{Graph, GraphStats, Recorder, RunReport, View};
pub use shader::KernelKey;
pub use tensor::{DType, F16Range, Tensor};
pub use tuning::{Autotune, Caps, GemmChoice, ParamsBinding, Tuning};
pub use wgpu;
