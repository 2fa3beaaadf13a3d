//! `worldtokens convert`: a source package or a starVLA framework checkpoint to the engine's
//! self-contained format (one memory-mappable safetensors file).

use crate::progress::{Progress, Unit};
use crate::synth::parse_store_dtype;
use clap::Args;
use std::path::PathBuf;
use worldtokens_engine::DType;
use worldtokens_models::layers::Quantization;
use worldtokens_models::tools::convert::convert;

#[derive(Args)]
pub struct ConvertArgs {
    /// A source package folder, a framework checkpoint (.safetensors or PyTorch .pt), or a converted file
    src: PathBuf,
    /// The converted file to write (e.g. policy.wt.safetensors)
    #[arg(long)]
    out: PathBuf,
    /// Storage dtype of the weight matrices: bf16, f16 or f32 (vectors stay f32)
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Folder with policy_config.json, config.json, tokenizer.json (framework checkpoints; default:
    /// the checkpoint's folder, then its parent)
    #[arg(long)]
    configs: Option<PathBuf>,
    /// Quantize the weight matrices (weight-only, round to nearest): int8 (one scale per output
    /// channel) or int4 (one scale per --group inputs). Norms, biases, embeddings, tables and the
    /// vision patch embedding stay as they are; the other matrices not quantized stay in --dtype
    #[arg(long, value_name = "int8|int4")]
    quantize: Option<String>,
    /// int4 group size: 32, 64 or 128 consecutive inputs share a scale (smaller: more accurate,
    /// 0.25 bits per weight more at 128 than nothing, 1 bit at 32)
    #[arg(long, default_value_t = 128, value_name = "G")]
    group: u32,
    /// Keep the matrices whose key matches PATTERN in --dtype (`*` any characters, `?` one; repeat
    /// the flag for several), e.g. --keep 'action_model.*' for a 16-bit action expert. A pattern
    /// matching one part of a fused layer (q|k|v, gate|up) keeps the whole layer; the blocks'
    /// stacked K/V are kept by their buffer's name (convert says which, if a pattern names a part)
    #[arg(long, value_name = "PATTERN")]
    keep: Vec<String>,
}

/// The quantization plan the flags ask for, if any.
fn plan(a: &ConvertArgs) -> Result<Option<Quantization>, String> {
    let format = match a.quantize.as_deref().map(str::to_ascii_lowercase).as_deref() {
        None => {
            if !a.keep.is_empty() || a.group != 128 {
                return Err("--keep and --group shape a quantization: add --quantize int8|int4".into());
            }
            return Ok(None);
        }
        Some("int8") => {
            if a.group != 128 {
                return Err("--group is for int4; int8 has one scale per output channel".into());
            }
            DType::Int8
        }
        Some("int4") => DType::int4(a.group).map_err(|e| format!("--group: {e}"))?,
        Some(other) => return Err(format!("--quantize {other}: use int8 or int4")),
    };
    Quantization::new(format, a.keep.clone()).map(Some).map_err(|e| e.to_string())
}

pub fn run(a: &ConvertArgs) -> Result<(), String> {
    let dtype = parse_store_dtype(&a.dtype)?;
    let quant = plan(a)?;
    if a.out.exists() {
        return Err(format!(
            "{} already exists; convert never overwrites (remove it or pick another --out)",
            a.out.display()
        ));
    }
    let mut bar: Option<Progress> = None;
    let report = convert(&a.src, a.configs.as_deref(), &a.out, dtype, quant.as_ref(), &mut |d, t| {
        bar.get_or_insert_with(|| Progress::new("convert", t, Unit::Bytes)).set(d)
    })
    .map_err(|e| e.to_string())?;
    println!("converted {}", report.source);
    println!("  kept {} tensors ({:.1} MB, matrices in {})", report.kept, report.bytes as f64 / 1e6, a.dtype);
    if let Some(q) = &quant {
        println!("  quantized {} matrices to {} (round to nearest)", report.quantized, q.format.name());
        if !report.unquantized.is_empty() {
            println!("  left {} matrices in {}:", report.unquantized.len(), a.dtype);
            print_by_reason(&report.unquantized);
        }
    }
    if report.dropped.is_empty() {
        println!("  dropped nothing");
    } else {
        println!("  dropped {} tensors the engine does not use:", report.dropped.len());
        print_by_reason(&report.dropped);
    }
    println!("wrote {}", report.out.display());
    Ok(())
}

/// (tensor, reason) pairs grouped by reason, in the order reasons first appear, four names shown
/// per reason.
fn print_by_reason(items: &[(String, impl AsRef<str>)]) {
    let mut groups: Vec<(&str, Vec<&str>)> = Vec::new();
    for (name, why) in items {
        match groups.iter_mut().find(|(w, _)| *w == why.as_ref()) {
            Some((_, v)) => v.push(name),
            None => groups.push((why.as_ref(), vec![name])),
        }
    }
    for (why, names) in groups {
        let shown: Vec<&str> = names.iter().take(4).copied().collect();
        let more = if names.len() > 4 { format!(", … ({} more)", names.len() - 4) } else { String::new() };
        println!("    {why}: {}{more}", shown.join(", "));
    }
}
