//! Adapter selection: real limits are requested, and a missing adapter says how to install one.

mod common;

use common::Setup;
use worldtokens_engine::device::{select_adapter, DeviceOptions};
use worldtokens_engine::wgpu;

#[test]
fn engine_runs_with_the_adapters_real_limits() {
    for c in common::configs() {
        let adapter =
            select_adapter(&DeviceOptions { adapter_name: Some(c.engine.gpu.info.name.clone()), ..Default::default() })
                .unwrap();
        assert_eq!(c.engine.limits(), &adapter.limits(), "device limits differ from the adapter's");
    }
    let fallback = common::engine(Setup::Fallback);
    assert!(fallback.gpu.features.is_empty(), "fallback configuration enabled {:?}", fallback.gpu.features);
    assert!(!fallback.caps.subgroups && !fallback.caps.timestamps);
}

/// The configurations are what they claim (`open` checks the enabled features; on lavapipe f16,
/// subgroups and timestamps): subgroup kernels run wherever the adapter has subgroups, except in
/// the fallback, and only the `unchecked` configuration skips wgpu's shader checks in a debug build.
#[test]
fn configurations_are_what_they_claim() {
    let setups: Vec<Setup> = common::configs().iter().map(|c| c.setup).collect();
    assert_eq!(setups, Setup::active());
    for c in common::configs() {
        let has = c.engine.gpu.adapter_features.contains(wgpu::Features::SUBGROUP);
        assert_eq!(c.engine.caps.subgroups, has && c.setup != Setup::Fallback, "{}", c.name());
        assert_eq!(c.engine.unchecked_shaders, c.setup == Setup::Unchecked || !cfg!(debug_assertions), "{}", c.name());
    }
}

#[test]
fn missing_adapter_explains_how_to_get_one() {
    let err =
        select_adapter(&DeviceOptions { adapter_name: Some("no such adapter 1234".into()), ..Default::default() })
            .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("no such adapter 1234") && msg.contains("mesa-vulkan-drivers"), "{msg}");
}

/// `#N` picks the adapter `devices` lists at index N, whatever its name (two GPUs of one model
/// share one); an index past the list, or no number, is an error listing the adapters.
#[test]
fn an_adapter_is_picked_by_its_index() {
    let adapters = worldtokens_engine::device::enumerate(None);
    for (i, a) in adapters.iter().enumerate() {
        let opts = DeviceOptions { adapter_name: Some(format!("#{i}")), ..Default::default() };
        let picked = select_adapter(&opts).unwrap().get_info();
        let want = a.get_info();
        assert_eq!((picked.name, picked.backend), (want.name.clone(), want.backend), "#{i}");
        assert_eq!(worldtokens_engine::device::selected_index(&adapters, &opts).unwrap(), i);
    }
    let past = format!("#{}", adapters.len());
    let err = select_adapter(&DeviceOptions { adapter_name: Some(past.clone()), ..Default::default() }).unwrap_err();
    assert!(err.to_string().contains(&format!("no adapter {past}")) && err.to_string().contains("#0"), "{err}");
    let err = select_adapter(&DeviceOptions { adapter_name: Some("#one".into()), ..Default::default() }).unwrap_err();
    assert!(err.to_string().contains("not an adapter index"), "{err}");
}
