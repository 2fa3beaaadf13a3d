//! worldtokens-models: the policy's networks described as engine graphs. Each model is composed
//! of the building blocks in `layers`, built from a prefix-scoped weight source (which loads the
//! weights, or only declares them for the manifest), and records its computation into a
//! `Recorder`; the engine owns compilation, caching and scheduling. `tools` holds what is built
//! around the models (presets, random checkpoints, the converter, benchmark shapes).

pub mod action_expert;
pub mod error;
pub mod layers;
pub mod policy;
pub mod qwen3vl;
pub mod tools;
pub mod world_adapter;

pub use error::{ModelError, Result};

// A `Policy` and its `CompiledPolicy` may be moved to another thread or shared behind a lock (a
// controller thread, the runtime's device thread): checked here at compile time, so a field that is
// not thread-safe cannot creep in (models/tests/threads.rs runs two compiled steps at once).
const _: () = {
    const fn send_sync<T: Send + Sync>() {}
    send_sync::<policy::Policy>();
    send_sync::<policy::CompiledPolicy<'static>>();
    send_sync::<worldtokens_engine::Engine>();
};
