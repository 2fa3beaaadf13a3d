//! One error type for the engine: every failure a user can cause says what happened and what to do.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// No adapter matched the selection; the message says what was searched and how to install one.
    NoAdapter(String),
    /// The adapter refused to create a device.
    Device(String),
    /// A tensor is larger than one storage binding may be on this adapter.
    BindingTooLarge { tensor: String, bytes: u64, limit: u64 },
    /// Shapes, dtypes or layouts that do not fit the operation.
    Shape(String),
    /// A shader failed to preprocess or compile (a bug in the engine, reported with the kernel key).
    Shader { kernel: String, message: String },
    /// A dispatch grid or other adapter limit would be exceeded.
    Limit(String),
    /// The GPU reported an error while running or reading back.
    Gpu(String),
    /// The device is gone (destroyed, reset after a fault or timeout, driver crash): nothing more
    /// can run on this `Engine`; a new one may be created.
    DeviceLost(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::NoAdapter(m) => write!(f, "no GPU adapter: {m}"),
            Error::Device(m) => write!(f, "device creation failed: {m}"),
            Error::BindingTooLarge { tensor, bytes, limit } => write!(
                f,
                "tensor `{tensor}` needs a {bytes}-byte storage binding but this adapter allows at most \
                 {limit} bytes (max_storage_buffer_binding_size); split the tensor, store it in a \
                 narrower dtype (bf16/f16), or use an adapter with larger limits"
            ),
            Error::Shape(m) => write!(f, "shape error: {m}"),
            Error::Shader { kernel, message } => write!(f, "shader `{kernel}` failed: {message}"),
            Error::Limit(m) => write!(f, "adapter limit exceeded: {m}"),
            Error::Gpu(m) => write!(f, "GPU error: {m}"),
            Error::DeviceLost(m) => write!(
                f,
                "the GPU device was lost ({m}); nothing more can run on this engine: drop it and everything made \
                 with it (policies, compiled steps) and create a new one"
            ),
        }
    }
}

impl std::error::Error for Error {}
