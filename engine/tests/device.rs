//! Adapter selection: real limits are requested, and a missing adapter says how to install one.

mod common;

use worldtokens_engine::device::{select_adapter, DeviceOptions};

#[test]
fn engine_runs_with_the_adapters_real_limits() {
    for c in common::configs() {
        let adapter =
            select_adapter(&DeviceOptions { adapter_name: Some(c.engine.gpu.info.name.clone()), ..Default::default() })
                .unwrap();
        assert_eq!(c.engine.limits(), &adapter.limits(), "device limits differ from the adapter's");
    }
    let fallback = &common::configs()[1].engine;
    assert!(fallback.gpu.features.is_empty(), "fallback configuration enabled {:?}", fallback.gpu.features);
    assert!(!fallback.caps.subgroups && !fallback.caps.timestamps);
}

#[test]
fn missing_adapter_explains_how_to_get_one() {
    let err =
        select_adapter(&DeviceOptions { adapter_name: Some("no such adapter 1234".into()), ..Default::default() })
            .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("no such adapter 1234") && msg.contains("mesa-vulkan-drivers"), "{msg}");
}
