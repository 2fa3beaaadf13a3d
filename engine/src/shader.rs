//! WGSL sources, the kernels' definitions and the small preprocessor that specializes them.
//!
//! Kernels are plain `.wgsl` files in `engine/shaders/` (all embedded at build time, by build.rs).
//! A specialization is a set of integer defines; the preprocessor resolves `#include "file"`,
//! `#if / #elif / #else / #endif` over expressions of the form `NAME`, `NAME == N`, `NAME != N`
//! joined by `||` or `&&`, substitutes each define as a whole-word integer literal, and writes the
//! kernel's parameter block where a file says `#params`: the WGSL struct generated from the
//! launcher's Rust declaration (`params!`), bound as the engine binds it ([`ParamsDecl`], or a constant). The
//! (kernel, defines) pair is the pipeline cache key.

use crate::error::{Error, Result};
use crate::tuning::{Caps, Tuning};
use std::fmt;

include!(concat!(env!("OUT_DIR"), "/shader_sources.rs"));

/// A launcher's parameter block as Rust lays it out (declared with `params!`): the WGSL struct
/// every specialization of its kernel binds at `@group(0) @binding(0)` is generated from it, and
/// a naga test holds the generated layout to this one (`engine/tests/params.rs`).
#[derive(Clone, Copy, Debug)]
pub struct ParamsLayout {
    /// The Rust struct's name.
    pub name: &'static str,
    /// `size_of` the struct, in bytes.
    pub size: usize,
    /// Every field in declaration order: (name, type, byte offset); types are u32, i32 or f32.
    pub fields: &'static [(&'static str, &'static str, usize)],
}

impl ParamsLayout {
    /// The WGSL struct `Params` of these fields.
    pub fn wgsl_struct(&self) -> String {
        let fields: String = self.fields.iter().map(|(n, t, _)| format!("    {n}: {t},\n")).collect();
        format!("struct Params {{\n{fields}}}\n")
    }

    /// The fields' values in `bytes` (4 each, in order) as WGSL literals; None where a value has
    /// no literal (a non-finite f32, i32::MIN) or the bytes are too few.
    fn literals(&self, bytes: &[u8]) -> Option<Vec<String>> {
        self.fields
            .iter()
            .enumerate()
            .map(|(i, (_, ty, _))| {
                let word = u32::from_le_bytes(bytes.get(4 * i..4 * i + 4)?.try_into().ok()?);
                match *ty {
                    "u32" => Some(format!("{word}u")),
                    "i32" if word as i32 != i32::MIN => Some(format!("{}i", word as i32)),
                    "f32" if f32::from_bits(word).is_finite() => Some(format!("{:?}f", f32::from_bits(word))),
                    _ => None,
                }
            })
            .collect()
    }
}

/// One kernel: a shader file that launchers dispatch (not one that is only included), with what
/// the engine and the tests need to know of it. Each launcher file defines its kernels' and the
/// table `kernels::KERNELS` lists them all.
#[derive(Debug)]
pub struct Kernel {
    /// The shader file (in `engine/shaders/`).
    pub file: &'static str,
    /// The parameter block its launcher writes.
    pub params: ParamsLayout,
    /// Whether `ParamsBinding::Inline` inlines its parameters (kernels with loops over the
    /// parameters' extents, where constant bounds pay: GEMM, attention); the others read them
    /// from storage there, as their pipelines would cost compile time without making a step
    /// faster.
    pub inline_params: bool,
    /// Every specialization its launcher can produce for a tuning and capabilities (the
    /// portability and layout tests translate each one).
    pub specializations: fn(&Tuning, &Caps) -> Vec<KernelKey>,
}

/// How a specialization's source binds its parameter block at `@group(0) @binding(0)` (the third
/// way, a constant, is [`KernelKey::source_inlined`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamsDecl {
    /// `var<uniform> p: Params`.
    Uniform,
    /// `var<storage, read> p: Params`.
    Storage,
}

/// A kernel plus the defines that specialize it. Defines are kept sorted so equal
/// specializations compare and hash equal (by the kernel's file and the defines).
#[derive(Clone, Debug)]
pub struct KernelKey {
    pub kernel: &'static Kernel,
    /// The kernel's file (`kernel.file`).
    pub shader: &'static str,
    pub defines: Vec<(&'static str, u32)>,
}

impl PartialEq for KernelKey {
    fn eq(&self, other: &Self) -> bool {
        (self.shader, &self.defines) == (other.shader, &other.defines)
    }
}
impl Eq for KernelKey {}
impl std::hash::Hash for KernelKey {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        (self.shader, &self.defines).hash(h)
    }
}
impl PartialOrd for KernelKey {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for KernelKey {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.shader, &self.defines).cmp(&(other.shader, &other.defines))
    }
}

impl KernelKey {
    pub fn new(kernel: &'static Kernel, defines: &[(&'static str, u32)]) -> KernelKey {
        let mut defines = defines.to_vec();
        defines.sort();
        defines.dedup_by(|a, b| a.0 == b.0);
        KernelKey { kernel, shader: kernel.file, defines }
    }

    pub fn get(&self, name: &str) -> Option<u32> {
        self.defines.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }

    /// The specialized WGSL text, its parameter block a uniform binding.
    pub fn source(&self) -> Result<String> {
        self.source_with(ParamsDecl::Uniform)
    }

    /// The specialized WGSL text with its parameter block bound as `decl` says.
    pub fn source_with(&self, decl: ParamsDecl) -> Result<String> {
        self.expand(match decl {
            ParamsDecl::Uniform => "@group(0) @binding(0) var<uniform> p: Params;",
            ParamsDecl::Storage => "@group(0) @binding(0) var<storage, read> p: Params;",
        })
    }

    /// The specialized WGSL text with its parameter block the constant `p` of these bytes'
    /// values (nothing bound at 0); None where a value has no WGSL literal.
    pub fn source_inlined(&self, params: &[u8]) -> Result<Option<String>> {
        let Some(values) = self.kernel.params.literals(params) else { return Ok(None) };
        self.expand(&format!("const p = Params({});", values.join(", "))).map(Some)
    }

    /// The preprocessed text, `#params` being the generated struct and then `declaration`.
    fn expand(&self, declaration: &str) -> Result<String> {
        let params = format!("{}{declaration}\n", self.kernel.params.wgsl_struct());
        preprocess(self.shader, &self.defines, &params)
            .map_err(|message| Error::Shader { kernel: self.to_string(), message })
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

/// Expand `shader` with `defines`, writing `params` (the parameter block's declarations) where a
/// file says `#params`. Errors name the file and line.
pub fn preprocess(shader: &str, defines: &[(&str, u32)], params: &str) -> Result<String, String> {
    let mut out = String::new();
    expand(shader, defines, params, &mut out, 0)?;
    Ok(out)
}

fn expand(file: &str, defines: &[(&str, u32)], params: &str, out: &mut String, depth: usize) -> Result<(), String> {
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
                expand(name, defines, params, out, depth + 1).map_err(|e| format!("{e} (included from {})", at()))?;
            }
        } else if t.starts_with("#params") {
            if active(&stack) {
                out.push_str(params);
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

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: ParamsLayout = ParamsLayout {
        name: "P",
        size: 16,
        fields: &[("n", "u32", 0), ("d", "i32", 4), ("eps", "f32", 8), ("s", "f32", 12)],
    };

    #[test]
    fn parameters_inline_as_a_constant_of_their_exact_values() {
        assert_eq!(LAYOUT.wgsl_struct(), "struct Params {\n    n: u32,\n    d: i32,\n    eps: f32,\n    s: f32,\n}\n");
        let words = |w: [u32; 4]| -> Vec<u8> { w.iter().flat_map(|w| w.to_le_bytes()).collect() };
        let bytes = words([7, (-3i32) as u32, 1e-6f32.to_bits(), 0.1f32.to_bits()]);
        assert_eq!(LAYOUT.literals(&bytes).unwrap().join(", "), "7u, -3i, 1e-6f, 0.1f");
        // What WGSL cannot write as a literal, or too few bytes: the block stays bound.
        assert!(LAYOUT.literals(&words([7, 0, f32::NAN.to_bits(), 0])).is_none());
        assert!(LAYOUT.literals(&words([7, i32::MIN as u32, 0, 0])).is_none());
        assert!(LAYOUT.literals(&bytes[..12]).is_none());
    }

    #[test]
    fn conditionals_and_substitution() {
        let s = preprocess("elementwise.wgsl", &[("WG", 64), ("OP", 4), ("ACT", 0)], "").unwrap();
        assert!(s.contains("@workgroup_size(64)"));
        assert!(s.contains("silu(av) * bv"));
        assert!(!s.contains("p.alpha * av;"));
        assert!(s.contains("var<storage, read> b"));
        let s = preprocess("elementwise.wgsl", &[("WG", 64), ("OP", 2), ("ACT", 0)], "").unwrap();
        assert!(!s.contains("var<storage, read> b"));
        assert!(s.contains("y[yi] + p.alpha * av"));
    }

    #[test]
    fn undefined_name_is_an_error() {
        let e = preprocess("elementwise.wgsl", &[("WG", 64), ("ACT", 0)], "").unwrap_err();
        assert!(e.contains("`OP` is not defined"), "{e}");
    }
}
