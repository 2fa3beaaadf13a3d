//! `worldtokens convert`: a source package or a starVLA framework checkpoint to the engine's
//! self-contained format (one memory-mappable safetensors file).

use crate::progress::{Progress, Unit};
use crate::synth::parse_store_dtype;
use clap::Args;
use std::path::PathBuf;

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
}

pub fn run(a: &ConvertArgs) -> Result<(), String> {
    let dtype = parse_store_dtype(&a.dtype)?;
    if a.out.exists() {
        return Err(format!(
            "{} already exists; convert never overwrites (remove it or pick another --out)",
            a.out.display()
        ));
    }
    let mut bar: Option<Progress> = None;
    let report =
        worldtokens_models::tools::convert::convert(&a.src, a.configs.as_deref(), &a.out, dtype, &mut |d, t| {
            bar.get_or_insert_with(|| Progress::new("convert", t, Unit::Bytes)).set(d)
        })
        .map_err(|e| e.to_string())?;
    println!("converted {}", report.source);
    println!("  kept {} tensors ({:.1} MB, matrices in {})", report.kept, report.bytes as f64 / 1e6, a.dtype);
    if report.dropped.is_empty() {
        println!("  dropped nothing");
    } else {
        println!("  dropped {} tensors the engine does not use:", report.dropped.len());
        let mut groups: Vec<(&str, Vec<&str>)> = Vec::new();
        for (name, why) in &report.dropped {
            match groups.iter_mut().find(|(w, _)| w == why) {
                Some((_, v)) => v.push(name),
                None => groups.push((why, vec![name])),
            }
        }
        for (why, names) in groups {
            let shown: Vec<&str> = names.iter().take(4).copied().collect();
            let more = if names.len() > 4 { format!(", … ({} more)", names.len() - 4) } else { String::new() };
            println!("    {why}: {}{more}", shown.join(", "));
        }
    }
    println!("wrote {}", report.out.display());
    Ok(())
}
