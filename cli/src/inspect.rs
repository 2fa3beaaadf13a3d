//! `worldtokens inspect`: what a policy package or converted file holds, without a GPU.

use crate::json::{self, Fields};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use worldtokens_loader::package::SCALE_SUFFIX;
use worldtokens_loader::policy::{Architecture, NormMode, VlmFeatures};
use worldtokens_loader::pt::PtArchive;
use worldtokens_loader::{Checkpoint, FileDtype, Package, PackageFormat};
use worldtokens_models::layers::{Placement, Quantization};
use worldtokens_models::policy::Policy;
use worldtokens_models::tools::presets::package_manifest;

#[derive(Args)]
pub struct InspectArgs {
    /// A source package folder, a converted file, or any checkpoint (.safetensors, .pt)
    path: PathBuf,
    /// Also list every tensor (name, dtype, shape)
    #[arg(long)]
    tensors: bool,
    /// Print one JSON object instead of text
    #[arg(long)]
    json: bool,
}

/// The parts of a policy by key prefix.
const PARTS: [(&str, &str); 4] = [
    ("vision", "model.visual."),
    ("language_model", "model.language_model."),
    ("world_adapter", "world_adapter."),
    ("action_expert", "action_model."),
];

/// One tensor of the `--json --tensors` listing.
#[derive(Serialize)]
struct TensorRow<'a> {
    name: &'a str,
    dtype: &'a str,
    shape: &'a [usize],
}

fn dtype_name(d: FileDtype) -> &'static str {
    match d {
        FileDtype::F64 => "f64",
        FileDtype::F32 => "f32",
        FileDtype::F16 => "f16",
        FileDtype::BF16 => "bf16",
        FileDtype::I64 => "i64",
        FileDtype::I8 => "i8",
        FileDtype::U8 => "u8",
        FileDtype::Other => "other",
    }
}

/// A checkpoint that is not a policy package (a framework checkpoint, a plain safetensors file):
/// its tensors grouped by key prefix, so one can see what a conversion would keep.
fn raw(a: &InspectArgs) -> Result<(), String> {
    let mut rows: Vec<(String, String, Vec<usize>)> = Vec::new();
    let is_pt = matches!(a.path.extension().and_then(|e| e.to_str()), Some("pt" | "pth" | "bin"));
    if is_pt {
        let ar = PtArchive::open(&a.path).map_err(|e| e.to_string())?;
        rows.extend(ar.tensors().iter().map(|t| (t.name.clone(), t.dtype.name().to_string(), t.shape.clone())));
    } else {
        let ck = Checkpoint::open(&a.path).map_err(|e| e.to_string())?;
        for n in ck.names() {
            let t = ck.get(n).expect("listed");
            rows.push((n.to_string(), dtype_name(t.dtype).to_string(), t.shape.to_vec()));
        }
    }
    let mut groups: Vec<(String, usize, usize)> = Vec::new();
    for (n, _, shape) in &rows {
        let depth = if n.starts_with("qwen_vl_interface.") { 4 } else { 1 };
        let prefix: String = n.split('.').take(depth).collect::<Vec<_>>().join(".");
        let count: usize = shape.iter().product();
        match groups.iter_mut().find(|(p, _, _)| *p == prefix) {
            Some(g) => {
                g.1 += 1;
                g.2 += count;
            }
            None => groups.push((prefix, 1, count)),
        }
    }
    if a.json {
        #[derive(Serialize)]
        struct Group<'a> {
            prefix: &'a str,
            tensors: usize,
            parameters: usize,
        }
        #[derive(Serialize)]
        struct Out<'a> {
            path: String,
            format: &'a str,
            groups: Vec<Group<'a>>,
            #[serde(skip_serializing_if = "Option::is_none")]
            tensors: Option<Vec<TensorRow<'a>>>,
        }
        let groups = groups.iter().map(|(p, n, c)| Group { prefix: p, tensors: *n, parameters: *c }).collect();
        let tensors =
            a.tensors.then(|| rows.iter().map(|(n, d, s)| TensorRow { name: n, dtype: d, shape: s }).collect());
        return json::print(&Out {
            path: a.path.display().to_string(),
            format: "checkpoint (not a policy package)",
            groups,
            tensors,
        });
    }
    println!(
        "{} — a checkpoint, not a policy package ({} tensors); `worldtokens convert` turns it into one",
        a.path.display(),
        rows.len()
    );
    for (p, n, c) in &groups {
        println!("  {p:<48} {n:>6} tensors {:>10.1} M params", *c as f64 / 1e6);
    }
    if a.tensors {
        for (n, d, s) in &rows {
            println!("  {n}  {d} {s:?}");
        }
    }
    Ok(())
}

pub fn run(a: &InspectArgs) -> Result<(), String> {
    let is_file = a.path.is_file();
    let p = match Package::open(&a.path) {
        Ok(p) => p,
        // Not a package but a readable checkpoint: show what it holds.
        Err(e)
            if is_file
                && (e.to_string().contains("not a converted worldtokens policy")
                    || a.path.extension().is_some_and(|x| x == "pt" || x == "pth" || x == "bin")) =>
        {
            return raw(a)
        }
        Err(e) => return Err(e.to_string()),
    };
    p.notes.iter().for_each(|n| eprintln!("note: {n}"));
    // The sizes were checked against the limits when the configs were parsed; the weights must be
    // what the configs call for, or the package would not load.
    worldtokens_models::tools::convert::check_weights(&p).map_err(|e| e.to_string())?;
    let cks: Vec<&Checkpoint> = match p.format {
        PackageFormat::Source => vec![&p.vlm_weights, &p.policy_weights],
        PackageFormat::Converted => vec![&p.vlm_weights],
    };
    // The dtype the matrices would run in by default.
    let runtime_dtype = Policy::runtime_dtype(&p, None).map_err(|e| e.to_string())?;
    let (runtime, rt_bytes) = (runtime_dtype.name().to_string(), runtime_dtype.bytes_for(1));
    let quantization = Quantization::of_checkpoint(cks[0]).map_err(|e| e.to_string())?;
    // Where the engine keeps each tensor, as the models declare it; tensors they do not read
    // (an unused lm_head, say) take no memory.
    let placements: std::collections::HashMap<String, Placement> = package_manifest(&p.vlm, &p.policy)
        .map_err(|e| e.to_string())?
        .into_iter()
        .map(|w| (w.key, w.placement))
        .collect();
    let mut parts = Vec::new();
    let mut dtypes: Vec<(&str, usize)> = Vec::new();
    let mut listing = Vec::new();
    for (part, prefix) in PARTS {
        let (mut params, mut gpu, mut host, mut file) = (0usize, 0usize, 0usize, 0usize);
        // Matrices per format (a quantized one is its integers plus `<key>_scale`).
        let mut formats: Vec<(String, usize)> = Vec::new();
        for ck in &cks {
            for name in ck.names().into_iter().filter(|n| n.starts_with(prefix)) {
                let t = ck.get(name).expect("listed");
                let mut n = t.len();
                file += t.bytes.len();
                let scale_of =
                    name.strip_suffix(SCALE_SUFFIX).filter(|b| placements.get(*b) == Some(&Placement::Matrix));
                if scale_of.is_some() {
                    gpu += t.bytes.len(); // a quantized matrix's f32 scales, uploaded as they are
                    continue;
                }
                match placements.get(name) {
                    Some(Placement::Host) => host += t.bytes.len(),
                    Some(Placement::Matrix) => {
                        let format = match t.dtype {
                            FileDtype::I8 => "int8".to_string(),
                            FileDtype::U8 => {
                                n *= 2;
                                let groups =
                                    ck.get(&format!("{name}{SCALE_SUFFIX}")).and_then(|s| s.shape.get(1).copied());
                                groups.map_or("int4".into(), |g| format!("int4-g{}", t.shape[1] * 2 / g.max(1)))
                            }
                            _ => runtime.clone(),
                        };
                        let cols =
                            if t.dtype == FileDtype::U8 { t.shape[1] * 2 } else { t.shape[1..].iter().product() };
                        gpu += match t.dtype {
                            FileDtype::I8 => t.shape[0] * cols.div_ceil(8) * 8,
                            FileDtype::U8 => t.shape[0] * cols / 2,
                            _ => t.shape[0] * cols.div_ceil(8) * 8 * rt_bytes,
                        };
                        match formats.iter_mut().find(|(f, _)| *f == format) {
                            Some((_, c)) => *c += 1,
                            None => formats.push((format, 1)),
                        }
                    }
                    Some(Placement::F32) => gpu += n * 4,
                    None => {}
                }
                params += n;
                let d = dtype_name(t.dtype);
                match dtypes.iter_mut().find(|(k, _)| *k == d) {
                    Some((_, c)) => *c += n,
                    None => dtypes.push((d, n)),
                }
                if a.tensors {
                    listing.push((name.to_string(), d, t.shape.to_vec()));
                }
            }
        }
        let formats = formats.iter().map(|(f, c)| format!("{f} ×{c}")).collect::<Vec<_>>().join(", ");
        parts.push((part, params, gpu, host, file, formats));
    }
    let cfg = &p.policy;
    let h = &cfg.action_head;
    let encoder = match cfg.architecture {
        Architecture::WorldTokens => cfg.world_adapter.hidden_size,
        Architecture::QwenGr00t => p.vlm.text.hidden_size,
    };
    // Detected from the weights: a self-attention block reads D-wide keys, a cross one encoder-wide.
    // When the encoder is as wide as the DiT the shapes cannot tell; the config decides then.
    let odd_k = p
        .policy_weights
        .get("action_model.model.transformer_blocks.1.attn1.to_k.weight")
        // Packed int4 holds two inputs a byte.
        .and_then(|t| t.shape.get(1).map(|k| if t.dtype == FileDtype::U8 { 2 * k } else { *k }));
    let variant = match odd_k {
        Some(k) if encoder != h.hidden_size && k == encoder => "legacy all-cross-attention",
        Some(k) if encoder != h.hidden_size && k == h.hidden_size => "interleaved cross/self-attention",
        _ if h.interleave_self_attention => "interleaved cross/self-attention",
        _ => "legacy all-cross-attention",
    };
    let arch = match cfg.architecture {
        Architecture::WorldTokens => "world_tokens",
        Architecture::QwenGr00t => "qwen_gr00t",
    };
    let features = match cfg.vlm_features {
        VlmFeatures::LastPrenorm => "last_prenorm".to_string(),
        VlmFeatures::LastNormed => "last_normed".to_string(),
        VlmFeatures::Layer(n) => format!("layer {n}"),
    };
    let norm = match (&p.statistics, cfg.normalization_mode) {
        (None, _) => "none (no statistics file: actions are returned normalized)".to_string(),
        (Some(_), NormMode::MinMax) => format!("min_max from {}", cfg.statistics_file),
        (Some(_), NormMode::Q99) => format!("q99 from {}", cfg.statistics_file),
    };
    let random = p.random_weights();
    let format = match p.format {
        PackageFormat::Source => "source package",
        PackageFormat::Converted => "converted (worldtokens-policy/1)",
    };
    let (v, t) = (&p.vlm.vision, &p.vlm.text);
    let total: usize = parts.iter().map(|x| x.1).sum();
    if a.json {
        #[derive(Serialize)]
        struct Part {
            parameters: usize,
            gpu_bytes: usize,
            host_bytes: usize,
            file_bytes: usize,
            /// Weight matrices per format, e.g. "int4-g128 ×196, bf16 ×2".
            matrices: String,
        }
        #[derive(Serialize)]
        struct Out<'a> {
            path: String,
            format: &'a str,
            architecture: &'a str,
            vlm_features: String,
            random_weights: bool,
            runtime_dtype: &'a str,
            /// The quantized format of the matrices, when the file is quantized.
            quantization: Option<&'a str>,
            quantization_keep: Option<&'a [String]>,
            file_dtypes: Fields<&'a str, usize>,
            parameters: usize,
            parts: Fields<&'a str, Part>,
            dit_variant: &'a str,
            cameras: &'a [String],
            normalization: String,
            #[serde(skip_serializing_if = "Option::is_none")]
            tensors: Option<Vec<TensorRow<'a>>>,
        }
        let parts = parts
            .iter()
            .map(|(n, parameters, gpu_bytes, host_bytes, file_bytes, matrices)| {
                let (parameters, gpu_bytes, host_bytes, file_bytes) =
                    (*parameters, *gpu_bytes, *host_bytes, *file_bytes);
                (*n, Part { parameters, gpu_bytes, host_bytes, file_bytes, matrices: matrices.clone() })
            })
            .collect();
        let tensors =
            a.tensors.then(|| listing.iter().map(|(n, d, s)| TensorRow { name: n, dtype: d, shape: s }).collect());
        return json::print(&Out {
            path: a.path.display().to_string(),
            format,
            architecture: arch,
            vlm_features: features,
            random_weights: random,
            runtime_dtype: &runtime,
            quantization: quantization.as_ref().map(|q| q.format.name()),
            quantization_keep: quantization.as_ref().map(|q| q.keep.as_slice()),
            file_dtypes: Fields(dtypes),
            parameters: total,
            parts: Fields(parts),
            dit_variant: variant,
            cameras: &cfg.cameras,
            normalization: norm,
            tensors,
        });
    }
    println!("{} — {format}{}", a.path.display(), if random { " (RANDOM weights)" } else { "" });
    println!(
        "architecture   {arch} (heads read {})",
        if arch == "world_tokens" { "the world tokens" } else { "the VLM features" }
    );
    println!("vlm            Qwen3-VL: vision {}×{} ({} heads), language model {}×{} ({} / {} heads, vocab {}), features {features}", v.hidden_size, v.depth, v.num_heads, t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads, t.vocab_size);
    if cfg.architecture == Architecture::WorldTokens {
        let w = &cfg.world_adapter;
        println!(
            "world adapter  {} queries × {}, {} blocks, {} heads, FFN {}",
            w.num_queries, w.hidden_size, w.num_layers, w.num_heads, w.ffn_size
        );
    }
    println!("action expert  DiT {} × {} blocks, {} heads, {variant}; {} actions × {} dims, state {}, {} future tokens, {} Euler steps", h.hidden_size, h.num_layers, h.num_heads, h.action_horizon, h.action_dim, h.state_dim, h.num_future_tokens, h.num_inference_steps);
    println!(
        "cameras        {}{}",
        cfg.cameras.join(", "),
        cfg.image_size.map(|[w, h]| format!(" (resized to {w}×{h})")).unwrap_or_default()
    );
    println!("normalization  {norm}");
    let dt: Vec<String> = dtypes.iter().map(|(d, n)| format!("{d} {:.1} M", *n as f64 / 1e6)).collect();
    println!("file dtypes    {}", dt.join(", "));
    if let Some(q) = &quantization {
        let keep = if q.keep.is_empty() { String::new() } else { format!(", kept in {runtime}: {}", q.keep.join(" ")) };
        println!("quantization   {} weight-only{keep}", q.format.name());
    }
    println!("parameters     {:.1} M in all (GPU bytes with 16-bit matrices in {runtime}):", total as f64 / 1e6);
    for (n, params, gpu, host, file, formats) in &parts {
        println!(
            "  {n:<15} {:>9.1} M params  {:>9.1} MB on GPU  {:>9.1} MB in files{}{}",
            *params as f64 / 1e6,
            *gpu as f64 / 1e6,
            *file as f64 / 1e6,
            if *host > 0 { format!("  {:.1} MB host-side tables", *host as f64 / 1e6) } else { String::new() },
            if formats.is_empty() { String::new() } else { format!("  matrices: {formats}") }
        );
    }
    if a.tensors {
        println!("tensors:");
        for (n, d, s) in &listing {
            println!("  {n}  {d} {s:?}");
        }
    }
    Ok(())
}
