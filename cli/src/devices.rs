//! `worldtokens devices`: what wgpu finds and what the engine would use.

use crate::json::{self, Fields};
use serde::Serialize;
use worldtokens_engine::device::{enumerate, selected_index};
use worldtokens_engine::{wgpu, DeviceOptions};

const FEATURES: &[(&str, wgpu::Features)] = &[
    ("shader-f16", wgpu::Features::SHADER_F16),
    ("subgroups", wgpu::Features::SUBGROUP),
    ("timestamp-query", wgpu::Features::TIMESTAMP_QUERY),
    ("timestamps-inside-passes", wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES),
    ("cooperative-matrix", wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX),
    ("pipeline-cache", wgpu::Features::PIPELINE_CACHE),
];

fn limits(l: &wgpu::Limits) -> Vec<(&'static str, u64)> {
    vec![
        ("max_storage_buffer_binding_size", l.max_storage_buffer_binding_size),
        ("max_buffer_size", l.max_buffer_size),
        ("max_storage_buffers_per_shader_stage", l.max_storage_buffers_per_shader_stage as u64),
        ("max_compute_workgroup_storage_size", l.max_compute_workgroup_storage_size as u64),
        ("max_compute_invocations_per_workgroup", l.max_compute_invocations_per_workgroup as u64),
        ("max_compute_workgroups_per_dimension", l.max_compute_workgroups_per_dimension as u64),
        ("min_storage_buffer_offset_alignment", l.min_storage_buffer_offset_alignment as u64),
    ]
}

pub fn run(opts: &DeviceOptions, json: bool) -> Result<(), String> {
    let adapters = enumerate(opts.backends);
    let picked = selected_index(&adapters, opts);
    let is_picked = |n: usize| picked.as_ref().is_ok_and(|&p| p == n);
    if json {
        #[derive(Serialize)]
        struct Adapter {
            /// `--adapter '#index'` picks this one.
            index: usize,
            name: String,
            backend: String,
            device_type: String,
            driver: String,
            picked: bool,
            features: Fields<&'static str, bool>,
            limits: Fields<&'static str, u64>,
        }
        #[derive(Serialize)]
        struct Out<'a> {
            adapters: Vec<Adapter>,
            picked: &'a str,
        }
        let picked_name = picked.as_ref().ok().map(|&p| adapters[p].get_info().name);
        let adapters = adapters
            .iter()
            .enumerate()
            .map(|(index, a)| {
                let i = a.get_info();
                let f = a.features();
                Adapter {
                    index,
                    backend: format!("{:?}", i.backend).to_lowercase(),
                    device_type: format!("{:?}", i.device_type),
                    driver: format!("{} {}", i.driver, i.driver_info).trim().to_string(),
                    picked: is_picked(index),
                    features: Fields(FEATURES.iter().map(|(n, x)| (*n, f.contains(*x))).collect()),
                    limits: Fields(limits(&a.limits())),
                    name: i.name,
                }
            })
            .collect();
        json::print(&Out { adapters, picked: picked_name.as_deref().unwrap_or("") })?;
    } else {
        if adapters.is_empty() {
            println!("no adapters found");
        }
        for (index, a) in adapters.iter().enumerate() {
            let i = a.get_info();
            let mark = if is_picked(index) { "  <- picked" } else { "" };
            println!("#{index} {} ({:?}, {:?}){mark}", i.name, i.backend, i.device_type);
            println!("  driver: {} {}", i.driver, i.driver_info);
            let f = a.features();
            let have: Vec<&str> = FEATURES.iter().filter(|(_, x)| f.contains(*x)).map(|(n, _)| *n).collect();
            println!("  features: {}", if have.is_empty() { "none of interest".to_string() } else { have.join(", ") });
            for (n, v) in limits(&a.limits()) {
                println!("  {n}: {v}");
            }
        }
    }
    picked.map(|_| ()).map_err(|e| e.to_string())
}
