//! Each launcher's parameter block is declared once, as a Rust struct (`engine/src/kernels`,
//! `params!`); the WGSL struct its kernel binds at `@group(0) @binding(0)` is generated from that
//! declaration where the shader says `#params`. The bytes one writes are the bytes the other
//! reads, so the two must agree to the byte: for every specialization the engine can dispatch,
//! the WGSL struct (laid out by naga from the preprocessed source) has the Rust struct's size
//! and, in order, its field names, types and offsets. And every kernel of the table is a shader
//! file the engine embeds.

use std::collections::{BTreeMap, BTreeSet};
use worldtokens_engine::kernels::{all_specializations, KERNELS};
use worldtokens_engine::shader::{ParamsLayout, SOURCES};
use worldtokens_engine::{Caps, Tuning};
use worldtokens_test_support::cores;

/// (name, type, byte offset) per field, as `ParamsLayout::fields` has them.
type Fields = Vec<(String, String, usize)>;

/// The struct bound as the uniform at group 0, binding 0: (its name, its size, its fields).
fn wgsl_params(module: &naga::Module) -> Result<(String, usize, Fields), String> {
    let binding = naga::ResourceBinding { group: 0, binding: 0 };
    let (_, var) = module
        .global_variables
        .iter()
        .find(|(_, v)| v.binding == Some(binding))
        .ok_or("nothing is bound at @group(0) @binding(0)")?;
    if var.space != naga::AddressSpace::Uniform {
        return Err(format!("@group(0) @binding(0) is in {:?}, not a uniform", var.space));
    }
    let ty = &module.types[var.ty];
    let name = ty.name.clone().unwrap_or_default();
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        return Err(format!("the uniform at binding 0 is a {:?}, not a struct", ty.inner));
    };
    let fields = members
        .iter()
        .map(|m| {
            let ty = match module.types[m.ty].inner {
                naga::TypeInner::Scalar(naga::Scalar::U32) => "u32".to_string(),
                naga::TypeInner::Scalar(naga::Scalar::I32) => "i32".to_string(),
                naga::TypeInner::Scalar(naga::Scalar::F32) => "f32".to_string(),
                ref other => format!("{other:?}"),
            };
            (m.name.clone().unwrap_or_default(), ty, m.offset as usize)
        })
        .collect();
    Ok((name, *span as usize, fields))
}

fn render(fields: &Fields) -> String {
    fields.iter().map(|(n, t, o)| format!("{n}: {t} @{o}")).collect::<Vec<_>>().join(", ")
}

/// Why the WGSL struct differs from the Rust one, or None.
fn mismatch(shader: &str, rust: &ParamsLayout, wgsl: &(String, usize, Fields)) -> Option<String> {
    let (name, size, fields) = wgsl;
    let want: Fields = rust.fields.iter().map(|&(n, t, o)| (n.to_string(), t.to_string(), o)).collect();
    if *size == rust.size && *fields == want {
        return None;
    }
    let first = want
        .iter()
        .zip(fields)
        .position(|(r, w)| r != w)
        .map_or("the field count".to_string(), |i| format!("field {i}"));
    Some(format!(
        "{shader}: WGSL `{name}` ({size} bytes) and Rust `{}` ({} bytes) differ first at {first}\n  WGSL: {}\n  Rust: {}",
        rust.name,
        rust.size,
        render(fields),
        render(&want)
    ))
}

#[test]
fn rust_and_wgsl_parameter_blocks_agree() {
    let caps = [
        Caps { subgroups: true, timestamps: true, timestamps_in_passes: true, f16: true, coop_f16: Some(16) },
        Caps { subgroups: true, timestamps: true, timestamps_in_passes: true, f16: true, coop_f16: Some(8) },
        Caps { subgroups: false, timestamps: false, timestamps_in_passes: false, f16: false, coop_f16: None },
    ];
    let keys = all_specializations(&[Tuning::SOFTWARE, Tuning::HARDWARE], &caps);
    // Failure message -> the specializations that show it (one message per layout, not per key).
    let mut failures: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut checked = BTreeSet::new();
    // Each key parsed on its own, on every core (half a minute on one).
    let problems = cores::map(&keys, |key| {
        let source = key.source().unwrap_or_else(|e| panic!("{e}"));
        let module = naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("{key}: WGSL parse: {}", e.emit_to_string(&source)));
        match wgsl_params(&module) {
            Ok(wgsl) => mismatch(key.shader, &key.kernel.params, &wgsl),
            Err(e) => Some(format!("{}: {e}", key.shader)),
        }
    });
    for (key, problem) in keys.iter().zip(problems) {
        if let Some(p) = problem {
            failures.entry(p).or_default().push(key.to_string());
        }
        checked.insert(key.shader);
    }
    let files: BTreeSet<&str> = KERNELS.iter().map(|k| k.file).collect();
    assert_eq!(files.len(), KERNELS.len(), "two kernels of the table name the same file");
    for k in KERNELS {
        if !SOURCES.iter().any(|(name, _)| *name == k.file) {
            failures.entry(format!("{}: the table names a shader file the engine does not embed", k.file)).or_default();
        }
        if !checked.contains(k.file) {
            failures.entry(format!("{}: a kernel of the table with no specialization", k.file)).or_default();
        }
    }
    let report: Vec<String> = failures
        .iter()
        .map(|(msg, keys)| match keys.first() {
            Some(k) => format!("{msg}\n  (in {} specialization(s), e.g. {k})", keys.len()),
            None => msg.clone(),
        })
        .collect();
    assert!(report.is_empty(), "parameter blocks disagree:\n{}", report.join("\n"));
}
