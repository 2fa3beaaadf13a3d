//! worldtokens-engine: the GPU runtime (adapter selection, tensors, cached pipelines, recorded
//! graphs replayed in one submit, GPU timing) and the library of WGSL kernels the policy runs on.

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

pub use device::{DeviceOptions, Gpu};
pub use engine::{Caps, CounterSnapshot, Engine, ParamsBinding, Tuning, WeightRows};
pub use error::{Error, Result};
pub use graph::{Graph, GraphStats, Recorder, RunReport, View};
pub use shader::KernelKey;
pub use tensor::{DType, F16Range, Tensor};
pub use tuner::{Autotune, TuningReport};
pub use wgpu;
