//! Shared test support: the engines (optional features on, forced off, and on the unchecked
//! shader path of release builds) and the one numeric comparison, from the workspace's
//! test-support crate. Seeded inputs come from `worldtokens_engine::rng::SplitMix64`.
#![allow(unused_imports)]

pub use worldtokens_test_support::compare::{assert_allclose, assert_close};
pub use worldtokens_test_support::engines::{
    config_name, configs, each, each_device, each_private, engine, runs_variant, Setup,
};
