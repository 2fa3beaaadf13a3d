//! Portability without the hardware: every specialization the engine can dispatch is translated
//! with naga to SPIR-V (Vulkan), MSL (Metal), HLSL (DX12) and GLSL ES 3.1 (GL) and validated, so a
//! backend-specific failure shows up in CI before a user on that backend meets it.
//!
//! Specializations with SUBGROUPS=1 are validated with the subgroup capability and skipped for GLSL:
//! wgpu's GL backend has no subgroups, so the engine only ever uses the fallbacks there. The others
//! are validated with no optional capability at all, except:
//!
//! * TILE16=1 (the tiled GEMM's f16 tiles, `enable f16;`): validated with naga's SHADER_FLOAT16,
//!   HLSL written for shader model 6.2 (the first with 16-bit types), no GLSL (wgpu's GL backend
//!   has no SHADER_F16, so the engine never selects them there);
//! * COOP=1 (cooperative matrices, `enable wgpu_cooperative_matrix;`): validated with
//!   COOPERATIVE_MATRIX, SHADER_FLOAT16 and SUBGROUP (the kernel reads `subgroup_id`), MSL written
//!   for 2.3 (naga's minimum for simdgroup matrices); neither HLSL nor GLSL, which naga 30 cannot
//!   write cooperative matrices for and whose wgpu backends (DX12, GL) never expose
//!   EXPERIMENTAL_COOPERATIVE_MATRIX.

use naga::valid::{Capabilities, ValidationFlags, Validator};
use worldtokens_engine::kernels::all_specializations;
use worldtokens_engine::shader::KernelKey;
use worldtokens_engine::{Caps, Tuning};
use worldtokens_test_support::cores;

/// SPIR-V's OpCooperativeMatrixMulAddKHR (SPV_KHR_cooperative_matrix).
const OP_COOP_MUL_ADD: u32 = 4459;

/// How many instructions of `opcode` a SPIR-V module has (walking instructions, not raw words).
fn count_op(words: &[u32], opcode: u32) -> usize {
    let (mut i, mut n) = (5, 0);
    while i < words.len() {
        let len = (words[i] >> 16) as usize;
        n += usize::from(words[i] & 0xffff == opcode);
        i += len.max(1);
    }
    n
}

/// Why `key` fails to validate or translate to any backend (empty when it does not).
fn translate(key: &KernelKey) -> Vec<String> {
    let mut failures = Vec::new();
    let subgroups = key.get("SUBGROUPS") == Some(1);
    let f16 = key.get("TILE16") == Some(1);
    let coop = key.get("COOP") == Some(1);
    let source = key.source().unwrap_or_else(|e| panic!("{e}"));
    let module = match naga::front::wgsl::parse_str(&source) {
        Ok(m) => m,
        Err(e) => {
            failures.push(format!("{key}: WGSL parse: {}", e.emit_to_string(&source)));
            return failures;
        }
    };
    let mut capabilities =
        if subgroups { Capabilities::SUBGROUP | Capabilities::SUBGROUP_BARRIER } else { Capabilities::empty() };
    if f16 {
        capabilities |= Capabilities::SHADER_FLOAT16;
    }
    if coop {
        capabilities |= Capabilities::COOPERATIVE_MATRIX | Capabilities::SUBGROUP;
    }
    let info = match Validator::new(ValidationFlags::all(), capabilities).validate(&module) {
        Ok(i) => i,
        Err(e) => {
            failures.push(format!("{key}: validation: {}", e.emit_to_string(&source)));
            return failures;
        }
    };
    match naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None) {
        Err(e) => failures.push(format!("{key}: SPIR-V: {e}")),
        // The cooperative kernels must really multiply with matrix instructions (four
        // accumulators per subgroup), not fall back to the twin's FMAs.
        Ok(words) if coop && count_op(&words, OP_COOP_MUL_ADD) != 4 => failures.push(format!(
            "{key}: SPIR-V has {} OpCooperativeMatrixMulAddKHR, expected 4",
            count_op(&words, OP_COOP_MUL_ADD)
        )),
        Ok(_) => {}
    }
    let msl_opts = naga::back::msl::Options { lang_version: if coop { (2, 3) } else { (2, 1) }, ..Default::default() };
    match naga::back::msl::write_string(&module, &info, &msl_opts, &naga::back::msl::PipelineOptions::default()) {
        Err(e) => failures.push(format!("{key}: MSL: {e}")),
        Ok((msl, _)) if coop && !msl.contains("simdgroup_multiply_accumulate") => {
            failures.push(format!("{key}: MSL without simdgroup_multiply_accumulate"))
        }
        Ok(_) => {}
    }
    if coop {
        return failures;
    }
    let shader_model = if f16 { naga::back::hlsl::ShaderModel::V6_2 } else { naga::back::hlsl::ShaderModel::V6_0 };
    let hlsl_opts = naga::back::hlsl::Options { shader_model, ..Default::default() };
    let mut hlsl = String::new();
    let hlsl_pipe = naga::back::hlsl::PipelineOptions::default();
    if let Err(e) = naga::back::hlsl::Writer::new(&mut hlsl, &hlsl_opts, &hlsl_pipe).write(&module, &info, None) {
        failures.push(format!("{key}: HLSL: {e}"));
    }
    if !subgroups && !f16 {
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
    failures
}

#[test]
fn every_specialization_translates_to_every_backend() {
    let caps = [
        Caps { subgroups: true, timestamps: true, timestamps_in_passes: true, f16: true, coop_f16: Some(16) },
        Caps { subgroups: true, timestamps: true, timestamps_in_passes: true, f16: true, coop_f16: Some(8) },
        Caps { subgroups: false, timestamps: false, timestamps_in_passes: false, f16: false, coop_f16: None },
    ];
    let keys = all_specializations(&[Tuning::SOFTWARE, Tuning::HARDWARE], &caps);
    assert!(keys.len() > 100, "only {} specializations enumerated", keys.len());
    // The cooperative kernels of both sizes and both twins' tile types are among them.
    for (name, want) in [("COOP", 1), ("TILE16", 0), ("TILE16", 1)] {
        assert!(
            keys.iter().any(|k| k.shader == "gemm_tiled.wgsl" && k.get(name) == Some(want) && k.get("HALF") == Some(1)),
            "no gemm_tiled.wgsl specialization with {name}={want}"
        );
    }
    for cm in [8, 16] {
        assert!(keys.iter().any(|k| k.get("COOP") == Some(1) && k.get("CM") == Some(cm)), "no COOP CM={cm} key");
    }
    // Each key on its own, on every core (a minute on one).
    let failures: Vec<String> = cores::map(&keys, translate).into_iter().flatten().collect();
    assert!(
        failures.is_empty(),
        "{} of {} specializations failed:\n{}",
        failures.len(),
        keys.len(),
        failures.join("\n")
    );
}
