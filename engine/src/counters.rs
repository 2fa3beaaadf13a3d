//! What the engine counts of the objects it creates on its device, so tests can assert that
//! replaying a graph creates nothing.

use std::sync::atomic::{AtomicU64, Ordering};

/// Objects created on the device since the engine opened it.
#[derive(Debug, Default)]
pub struct Counters {
    pub pipelines: AtomicU64,
    pub bind_groups: AtomicU64,
    pub buffers: AtomicU64,
    pub shader_modules: AtomicU64,
    /// Of the pipelines, those compiled with a parameter block inlined.
    pub inlined: AtomicU64,
    /// Parameter blocks that were to be inlined but could not be (the bound pipeline served).
    pub inline_refused: AtomicU64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CounterSnapshot {
    pub pipelines: u64,
    pub bind_groups: u64,
    pub buffers: u64,
    pub shader_modules: u64,
    pub inlined: u64,
    pub inline_refused: u64,
}

impl Counters {
    pub fn snapshot(&self) -> CounterSnapshot {
        CounterSnapshot {
            pipelines: self.pipelines.load(Ordering::Relaxed),
            bind_groups: self.bind_groups.load(Ordering::Relaxed),
            buffers: self.buffers.load(Ordering::Relaxed),
            shader_modules: self.shader_modules.load(Ordering::Relaxed),
            inlined: self.inlined.load(Ordering::Relaxed),
            inline_refused: self.inline_refused.load(Ordering::Relaxed),
        }
    }
    pub(crate) fn add(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }
}
