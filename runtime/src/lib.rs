//! worldtokens-runtime: what every front end of a policy shares — the command line's `act`, the
//! websocket server, the Python module and the C ABI — so each of them only translates its
//! own wire format:
//!
//! * [`Request`]: one observation, with one meaning of every field (a `seed` is the same noise
//!   everywhere) and one place that checks it against the policy ([`Request::check`]);
//! * [`Session`]: an engine with a loaded policy and what clients may know of it ([`Metadata`]),
//!   and [`Steps`]: its compiled control steps, one per view geometry, built on first use;
//! * [`Runner`]: a session on a device thread of its own that several callers share, running
//!   the requests that queue together as one batch when asked to ([`Batching`]);
//! * [`cache`]: the cache folder (the built-in policy, the kernel choices).

pub mod cache;
mod error;
mod metadata;
mod request;
pub mod runner;
mod session;

pub use error::{Error, Field, Invalid, Result};
pub use metadata::Metadata;
pub use request::{Noise, Prefix, Request, Schedule, State};
pub use runner::{Answer, Runner};
pub use session::{Batching, Options, Reply, Session, Steps};
