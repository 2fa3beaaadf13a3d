//! `worldtokens inspect`: what a policy package or converted file holds, without a GPU.

use crate::json::{self, Fields};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use worldtokens_loader::policy::{Architecture, NormMode, VlmFeatures};
use worldtokens_loader::pt::PtArchive;
use worldtokens_loader::{Checkpoint, FileDtype, Package, PackageFormat};
use worldtokens_models::layers::Placement;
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
    let (runtime, rt_bytes) = (runtime_dtype.name().to_string(), runtime_dtype.bytes());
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
        let (mut params, mut gpu, mut host) = (0usize, 0usize, 0usize);
        for ck in &cks {
            for name in ck.names().into_iter().filter(|n| n.starts_with(prefix)) {
                let t = ck.get(name).expect("listed");
                let n = t.len();
                params += n;
                match placements.get(name) {
                    Some(Placement::Host) => host += t.bytes.len(),
                    Some(Placement::Matrix) => {
                        let cols = t.shape[1..].iter().product::<usize>();
                        gpu += t.shape[0] * cols.div_ceil(8) * 8 * rt_bytes;
                    }
                    Some(Placement::F32) => gpu += n * 4,
                    None => {}
                }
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
        parts.push((part, params, gpu, host));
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
        .and_then(|t| t.shape.get(1).copied());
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
        }
        #[derive(Serialize)]
        struct Out<'a> {
            path: String,
            format: &'a str,
            architecture: &'a str,
            vlm_features: String,
            random_weights: bool,
            runtime_dtype: &'a str,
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
            .map(|&(n, parameters, gpu_bytes, host_bytes)| (n, Part { parameters, gpu_bytes, host_bytes }))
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
    println!("parameters     {:.1} M in all (GPU bytes with matrices in {runtime}):", total as f64 / 1e6);
    for (n, params, gpu, host) in &parts {
        println!(
            "  {n:<15} {:>9.1} M params  {:>9.1} MB on GPU{}",
            *params as f64 / 1e6,
            *gpu as f64 / 1e6,
            if *host > 0 { format!("  {:.1} MB host-side tables", *host as f64 / 1e6) } else { String::new() }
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
