//! Portability without the hardware: every specialization the engine can dispatch is translated
//! with naga to SPIR-V (Vulkan), MSL (Metal), HLSL (DX12) and GLSL ES 3.1 (GL) and validated, so a
//! backend-specific failure shows up in CI before a user on that backend meets it.
//!
//! Specializations with SUBGROUPS=1 are validated with the subgroup capability and skipped for GLSL:
//! wgpu's GL backend has no subgroups, so the engine only ever uses the fallbacks there. The others
//! are validated with no optional capability at all.

use naga::valid::{Capabilities, ValidationFlags, Validator};
use worldtokens_engine::kernels::all_specializations;
use worldtokens_engine::{Caps, Tuning};

#[test]
fn every_specialization_translates_to_every_backend() {
    let caps = [
        Caps { subgroups: true, timestamps: true, timestamps_in_passes: true },
        Caps { subgroups: false, timestamps: false, timestamps_in_passes: false },
    ];
    let keys = all_specializations(&[Tuning::SOFTWARE, Tuning::HARDWARE], &caps);
    assert!(keys.len() > 100, "only {} specializations enumerated", keys.len());
    let mut failures = Vec::new();
    for key in &keys {
        let subgroups = key.get("SUBGROUPS") == Some(1);
        let source = key.source().unwrap_or_else(|e| panic!("{e}"));
        let module = match naga::front::wgsl::parse_str(&source) {
            Ok(m) => m,
            Err(e) => {
                failures.push(format!("{key}: WGSL parse: {}", e.emit_to_string(&source)));
                continue;
            }
        };
        let capabilities =
            if subgroups { Capabilities::SUBGROUP | Capabilities::SUBGROUP_BARRIER } else { Capabilities::empty() };
        let info = match Validator::new(ValidationFlags::all(), capabilities).validate(&module) {
            Ok(i) => i,
            Err(e) => {
                failures.push(format!("{key}: validation: {}", e.emit_to_string(&source)));
                continue;
            }
        };
        if let Err(e) = naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None) {
            failures.push(format!("{key}: SPIR-V: {e}"));
        }
        let msl_opts = naga::back::msl::Options { lang_version: (2, 1), ..Default::default() };
        if let Err(e) =
            naga::back::msl::write_string(&module, &info, &msl_opts, &naga::back::msl::PipelineOptions::default())
        {
            failures.push(format!("{key}: MSL: {e}"));
        }
        let hlsl_opts =
            naga::back::hlsl::Options { shader_model: naga::back::hlsl::ShaderModel::V6_0, ..Default::default() };
        let mut hlsl = String::new();
        let hlsl_pipe = naga::back::hlsl::PipelineOptions::default();
        if let Err(e) = naga::back::hlsl::Writer::new(&mut hlsl, &hlsl_opts, &hlsl_pipe).write(&module, &info, None) {
            failures.push(format!("{key}: HLSL: {e}"));
        }
        if !subgroups {
            let mut glsl = String::new();
            let pipe = naga::back::glsl::PipelineOptions {
                shader_stage: naga::ShaderStage::Compute,
                entry_point: "main".into(),
                multiview: None,
            };
            let opts = naga::back::glsl::Options::default();
            let r = naga::back::glsl::Writer::new(&mut glsl, &module, &info, &opts, &pipe, Default::default())
                .and_then(|mut w| w.write().map(|_| ()));
            if let Err(e) = r {
                failures.push(format!("{key}: GLSL: {e}"));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} specializations failed:\n{}",
        failures.len(),
        keys.len(),
        failures.join("\n")
    );
}
