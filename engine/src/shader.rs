//! WGSL sources and the small preprocessor that specializes them.
//!
//! Kernels are plain `.wgsl` files in `shaders/`. A specialization is a set of integer defines; the
//! preprocessor resolves `#include "file"`, `#if / #elif / #else / #endif` over expressions of the
//! form `NAME`, `NAME == N`, `NAME != N` joined by `||` or `&&`, and substitutes each define as a
//! whole-word integer literal. The (shader, defines) pair is the pipeline cache key.

use crate::error::{Error, Result};
use std::fmt;

/// Every shader file, embedded at build time.
pub const SOURCES: &[(&str, &str)] = &[
    ("common.wgsl", include_str!("../../shaders/common.wgsl")),
    ("weights.wgsl", include_str!("../../shaders/weights.wgsl")),
    ("reduce.wgsl", include_str!("../../shaders/reduce.wgsl")),
    ("gemm_params.wgsl", include_str!("../../shaders/gemm_params.wgsl")),
    ("gemm_epilogue.wgsl", include_str!("../../shaders/gemm_epilogue.wgsl")),
    ("gemm.wgsl", include_str!("../../shaders/gemm.wgsl")),
    ("gemm_tiled.wgsl", include_str!("../../shaders/gemm_tiled.wgsl")),
    ("norm.wgsl", include_str!("../../shaders/norm.wgsl")),
    ("rope.wgsl", include_str!("../../shaders/rope.wgsl")),
    ("attention_mask.wgsl", include_str!("../../shaders/attention_mask.wgsl")),
    ("attention.wgsl", include_str!("../../shaders/attention.wgsl")),
    ("flash.wgsl", include_str!("../../shaders/flash.wgsl")),
    ("elementwise.wgsl", include_str!("../../shaders/elementwise.wgsl")),
    ("rows.wgsl", include_str!("../../shaders/rows.wgsl")),
    ("sinusoid.wgsl", include_str!("../../shaders/sinusoid.wgsl")),
];

/// A shader file plus the defines that specialize it. Defines are kept sorted so equal
/// specializations compare and hash equal.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct KernelKey {
    pub shader: &'static str,
    pub defines: Vec<(&'static str, u32)>,
}

impl KernelKey {
    pub fn new(shader: &'static str, defines: &[(&'static str, u32)]) -> KernelKey {
        let mut defines = defines.to_vec();
        defines.sort();
        defines.dedup_by(|a, b| a.0 == b.0);
        KernelKey { shader, defines }
    }

    pub fn get(&self, name: &str) -> Option<u32> {
        self.defines.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }

    /// The specialized WGSL text.
    pub fn source(&self) -> Result<String> {
        preprocess(self.shader, &self.defines).map_err(|message| Error::Shader { kernel: self.to_string(), message })
    }
}

impl fmt::Display for KernelKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d: Vec<String> = self.defines.iter().map(|(n, v)| format!("{n}={v}")).collect();
        write!(f, "{}[{}]", self.shader, d.join(","))
    }
}

fn source_of(name: &str) -> Result<&'static str, String> {
    SOURCES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s).ok_or_else(|| format!("unknown shader file `{name}`"))
}

/// Expand `shader` with `defines`. Errors name the file and line.
pub fn preprocess(shader: &str, defines: &[(&str, u32)]) -> Result<String, String> {
    let mut out = String::new();
    expand(shader, defines, &mut out, 0)?;
    Ok(out)
}

fn expand(file: &str, defines: &[(&str, u32)], out: &mut String, depth: usize) -> Result<(), String> {
    if depth > 8 {
        return Err(format!("include nesting too deep at `{file}`"));
    }
    let text = source_of(file)?;
    // Stack of (this branch active, some branch of this #if already taken, parent active).
    let mut stack: Vec<(bool, bool, bool)> = Vec::new();
    let active = |stack: &Vec<(bool, bool, bool)>| stack.last().is_none_or(|s| s.0);
    for (no, line) in text.lines().enumerate() {
        let at = || format!("{file}:{}", no + 1);
        let t = line.trim_start();
        if let Some(rest) = t.strip_prefix("#include") {
            if active(&stack) {
                let name = rest.trim().trim_matches('"');
                expand(name, defines, out, depth + 1).map_err(|e| format!("{e} (included from {})", at()))?;
            }
        } else if let Some(expr) = t.strip_prefix("#if ") {
            let parent = active(&stack);
            let v = parent && eval(expr, defines).map_err(|e| format!("{}: {e}", at()))?;
            stack.push((v, v, parent));
        } else if let Some(expr) = t.strip_prefix("#elif ") {
            let top = stack.last_mut().ok_or_else(|| format!("{}: #elif without #if", at()))?;
            let v = top.2 && !top.1 && eval(expr, defines).map_err(|e| format!("{}: {e}", at()))?;
            top.0 = v;
            top.1 |= v;
        } else if t.starts_with("#else") {
            let top = stack.last_mut().ok_or_else(|| format!("{}: #else without #if", at()))?;
            top.0 = top.2 && !top.1;
            top.1 = true;
        } else if t.starts_with("#endif") {
            stack.pop().ok_or_else(|| format!("{}: #endif without #if", at()))?;
        } else if t.starts_with('#') {
            return Err(format!("{}: unknown directive `{t}`", at()));
        } else if active(&stack) {
            substitute(line, defines, out);
            out.push('\n');
        }
    }
    if !stack.is_empty() {
        return Err(format!("{file}: unterminated #if"));
    }
    Ok(())
}

fn lookup(name: &str, defines: &[(&str, u32)]) -> Result<u32, String> {
    defines
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, v)| *v)
        .ok_or_else(|| format!("`{name}` is not defined for this specialization"))
}

fn eval(expr: &str, defines: &[(&str, u32)]) -> Result<bool, String> {
    let expr = expr.trim();
    if expr.contains("||") {
        for part in expr.split("||") {
            if eval(part, defines)? {
                return Ok(true);
            }
        }
        return Ok(false);
    }
    if expr.contains("&&") {
        for part in expr.split("&&") {
            if !eval(part, defines)? {
                return Ok(false);
            }
        }
        return Ok(true);
    }
    let num = |s: &str| s.trim().parse::<u32>().map_err(|_| format!("expected an integer, found `{}`", s.trim()));
    if let Some((a, b)) = expr.split_once("==") {
        return Ok(lookup(a.trim(), defines)? == num(b)?);
    }
    if let Some((a, b)) = expr.split_once("!=") {
        return Ok(lookup(a.trim(), defines)? != num(b)?);
    }
    Ok(lookup(expr, defines)? != 0)
}

/// Replace whole-word define names by their values.
fn substitute(line: &str, defines: &[(&str, u32)], out: &mut String) {
    let bytes = line.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i];
        if c.is_ascii_alphabetic() || c == b'_' {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                i += 1;
            }
            let word = &line[start..i];
            match defines.iter().find(|(n, _)| *n == word) {
                Some((_, v)) => out.push_str(&v.to_string()),
                None => out.push_str(word),
            }
        } else {
            let ch = line[i..].chars().next().unwrap_or(' ');
            out.push(ch);
            i += ch.len_utf8();
        }
    }
}

/// The declaration of a kernel's parameter block, as every shader writes it.
pub const PARAMS_DECLARATION: &str = "@group(0) @binding(0) var<uniform> p: Params;";

/// `source` with its parameter block replaced by a constant of these values (`params`: the
/// block's bytes, scalar fields of 4 bytes in the order of `struct Params`), so the driver's
/// compiler sees the loop bounds and offsets of one dispatch as constants (llvmpipe: see
/// `Engine::pipeline`). None where that cannot be written: no such block, a field that is not a
/// u32, i32 or f32, fewer bytes than fields, or a value WGSL has no literal for (a non-finite
/// f32, i32::MIN).
pub fn inline_params(source: &str, params: &[u8]) -> Option<String> {
    let start = source.find("struct Params {")?;
    let body = &source[start + "struct Params {".len()..];
    let body = &body[..body.find('}')?];
    let mut values = Vec::new();
    let fields = body.lines().map(|l| l.split("//").next().unwrap_or("")).flat_map(|l| l.split(','));
    for field in fields.map(str::trim).filter(|f| !f.is_empty()) {
        let (_, ty) = field.split_once(':')?;
        let at = 4 * values.len();
        let word = u32::from_le_bytes(params.get(at..at + 4)?.try_into().ok()?);
        values.push(match ty.trim() {
            "u32" => format!("{word}u"),
            "i32" if word as i32 != i32::MIN => format!("{}i", word as i32),
            "f32" if f32::from_bits(word).is_finite() => format!("{:?}f", f32::from_bits(word)),
            _ => return None,
        });
    }
    if !source.contains(PARAMS_DECLARATION) {
        return None;
    }
    Some(source.replacen(PARAMS_DECLARATION, &format!("const p = Params({});", values.join(", ")), 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameters_inline_as_a_constant_of_their_exact_values() {
        let src =
            "struct Params {\n    n: u32,\n    // a comment, with a comma\n    d: i32,\n    eps: f32, s: f32,\n}\n\
                   @group(0) @binding(0) var<uniform> p: Params;\nfn f() -> u32 { return p.n; }\n";
        let bytes: Vec<u8> =
            [7u32, (-3i32) as u32, 1e-6f32.to_bits(), 0.1f32.to_bits()].iter().flat_map(|w| w.to_le_bytes()).collect();
        let out = inline_params(src, &bytes).unwrap();
        assert!(out.contains("const p = Params(7u, -3i, 1e-6f, 0.1f);"), "{out}");
        assert!(!out.contains("var<uniform>"));
        // What WGSL cannot write as a literal, or too few bytes: the block stays bound.
        let nan: Vec<u8> = [7u32, 0, f32::NAN.to_bits(), 0].iter().flat_map(|w| w.to_le_bytes()).collect();
        assert!(inline_params(src, &nan).is_none());
        let min: Vec<u8> = [7u32, i32::MIN as u32, 0, 0].iter().flat_map(|w| w.to_le_bytes()).collect();
        assert!(inline_params(src, &min).is_none());
        assert!(inline_params(src, &bytes[..12]).is_none());
        assert!(inline_params(&src.replace("eps: f32", "eps: vec2<f32>"), &bytes).is_none());
    }

    #[test]
    fn conditionals_and_substitution() {
        let s = preprocess("elementwise.wgsl", &[("WG", 64), ("OP", 4), ("ACT", 0)]).unwrap();
        assert!(s.contains("@workgroup_size(64)"));
        assert!(s.contains("silu(av) * bv"));
        assert!(!s.contains("p.alpha * av;"));
        assert!(s.contains("var<storage, read> b"));
        let s = preprocess("elementwise.wgsl", &[("WG", 64), ("OP", 2), ("ACT", 0)]).unwrap();
        assert!(!s.contains("var<storage, read> b"));
        assert!(s.contains("y[yi] + p.alpha * av"));
    }

    #[test]
    fn undefined_name_is_an_error() {
        let e = preprocess("elementwise.wgsl", &[("WG", 64), ("ACT", 0)]).unwrap_err();
        assert!(e.contains("`OP` is not defined"), "{e}");
    }
}
