//! `worldtokens encode`: run the Qwen3-VL of a Hugging Face checkpoint folder on camera views and
//! an instruction, print a summary, and optionally dump the tensors.

use crate::json::{self, Fields};
use clap::Args;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use worldtokens_engine::{DType, DeviceOptions, Engine};
use worldtokens_loader::{Checkpoint, PreprocessConfig, Qwen3VlConfig, Rgb8, Tokenizer};
use worldtokens_models::qwen3vl::{positions, prompt, Text, Vision, VisionFeatures};

#[derive(Args)]
pub struct EncodeArgs {
    /// Hugging Face Qwen3-VL folder (config.json, model.safetensors or shards, tokenizer.json)
    #[arg(long)]
    model: PathBuf,
    /// A camera view (PNG or JPEG); repeat for several views, in camera order
    #[arg(long = "image", required = true)]
    images: Vec<PathBuf>,
    /// The instruction
    #[arg(long)]
    instruction: String,
    /// Write vision.pixel_values, vlm.input_ids, vlm.position_ids, vlm.hidden_prenorm and
    /// vlm.hidden_normed to this safetensors file
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Storage dtype of the weight matrices on the GPU: bf16, f16 or f32 (int8 / int4 quantize them)
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Print one JSON object instead of text
    #[arg(long)]
    json: bool,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

pub fn run(opts: &DeviceOptions, a: &EncodeArgs) -> Result<(), String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let dtype = DType::parse(&a.dtype).map_err(|e| err(&e))?;
    let t0 = Instant::now();
    let e = Engine::new(opts).map_err(|e| err(&e))?;
    let device_ms = ms(t0);

    let t = Instant::now();
    let cfg = Qwen3VlConfig::open(&a.model).map_err(|e| err(&e))?;
    let pre = PreprocessConfig::open(&a.model).map_err(|e| err(&e))?;
    pre.check_against(&cfg.vision).map_err(|e| err(&e))?;
    let tok = Tokenizer::open(&a.model).map_err(|e| err(&e))?;
    let mut ck = Checkpoint::open(&a.model).map_err(|e| err(&e))?;
    // A source checkpoint nothing has checked yet: NaN or infinity is refused at load, by key.
    ck.check_finite();
    let ck = Arc::new(ck);
    let mut pixels = Vec::new();
    let mut grids = Vec::new();
    for path in &a.images {
        let p = pre.patches(&Rgb8::open(path).map_err(|e| err(&e))?).map_err(|e| err(&e))?;
        pixels.extend_from_slice(&p.values);
        grids.push(p.grid_thw);
    }
    let prompt = prompt::build(&tok, &cfg, &grids, &a.instruction).map_err(|e| err(&e))?;
    let pos = positions::position_ids(&prompt.input_ids, cfg.image_token_id, &grids, cfg.vision.spatial_merge_size)
        .map_err(|e| err(&e))?;
    let vision = Vision::load(&e, &ck, &cfg.vision, dtype).map_err(|e| err(&e))?;
    let text = Text::load(&e, ck.clone(), &cfg.text, dtype).map_err(|e| err(&e))?;
    let load_ms = ms(t);

    let t = Instant::now();
    let mut rec = e.recorder();
    let vio = vision.record(&mut rec, &grids).map_err(|e| err(&e))?;
    let feats = VisionFeatures {
        image_embeds: &vio.image_embeds,
        deepstack: &vio.deepstack,
        positions: &prompt.image_positions,
    };
    let s = prompt.input_ids.len();
    let tio = text.record(&mut rec, s, Some(feats), false, None).map_err(|e| err(&e))?;
    let (o_pre, o_norm) =
        (rec.output(&tio.hidden_prenorm).map_err(|e| err(&e))?, rec.output(&tio.hidden_normed).map_err(|e| err(&e))?);
    let graph = rec.finish().map_err(|e| err(&e))?;
    let build_ms = ms(t);

    let t = Instant::now();
    e.write(&vio.pixel_values, &pixels).map_err(|e| err(&e))?;
    e.write(&tio.embeds, &text.embed(&prompt.input_ids).map_err(|e| err(&e))?).map_err(|e| err(&e))?;
    let (cos, sin) = positions::mrope_tables(&pos, &cfg.text);
    e.write(&tio.rope_cos, &cos).map_err(|e| err(&e))?;
    e.write(&tio.rope_sin, &sin).map_err(|e| err(&e))?;
    let report = graph.run().map_err(|e| err(&e))?;
    let run_ms = ms(t);

    let d = cfg.text.hidden_size;
    if let Some(path) = &a.dump {
        let ids: Vec<i64> = prompt.input_ids.iter().map(|&v| v as i64).collect();
        let flat_pos: Vec<i64> = pos.concat();
        dump(
            path,
            &[
                ("vision.pixel_values", Data::F32(&pixels), vec![pixels.len() / pre.patch_dim(), pre.patch_dim()]),
                ("vlm.input_ids", Data::I64(&ids), vec![s]),
                ("vlm.position_ids", Data::I64(&flat_pos), vec![3, s]),
                ("vlm.hidden_prenorm", Data::F32(&report.outputs[o_pre]), vec![s, d]),
                ("vlm.hidden_normed", Data::F32(&report.outputs[o_norm]), vec![s, d]),
            ],
        )?;
    }
    if a.json {
        #[derive(serde::Serialize)]
        struct Timing<'a> {
            device: f64,
            load: f64,
            build: f64,
            run: f64,
            gpu: Fields<&'a str, f64>,
        }
        #[derive(serde::Serialize)]
        struct Out<'a> {
            adapter: String,
            tokens: usize,
            image_tokens: usize,
            hidden_size: usize,
            dtype: &'a str,
            timing_ms: Timing<'a>,
        }
        let gpu = Fields(report.gpu_ms.iter().map(|(n, v)| (n.as_str(), *v)).collect());
        json::print(&Out {
            adapter: e.gpu.describe(),
            tokens: s,
            image_tokens: prompt.image_positions.len(),
            hidden_size: d,
            dtype: dtype.name(),
            timing_ms: Timing { device: device_ms, load: load_ms, build: build_ms, run: run_ms, gpu },
        })?;
    } else {
        println!("adapter: {}", e.gpu.describe());
        let g: Vec<String> =
            grids.iter().map(|g| format!("{}x{}", g[1] * pre.patch_size, g[2] * pre.patch_size)).collect();
        println!(
            "prompt: {s} tokens ({} image tokens from {} views resized to {}); hidden {s} x {d}, weights {}",
            prompt.image_positions.len(),
            grids.len(),
            g.join(", "),
            dtype.name()
        );
        let regions: Vec<String> = report.gpu_ms.iter().map(|(n, v)| format!("{n} {v:.1} ms")).collect();
        println!(
            "time: device {device_ms:.0} ms, load {load_ms:.0} ms, graph build {build_ms:.0} ms, run {run_ms:.1} ms{}",
            if regions.is_empty() { String::new() } else { format!(" (GPU: {})", regions.join(", ")) }
        );
        if let Some(p) = &a.dump {
            println!("wrote {}", p.display());
        }
    }
    Ok(())
}

pub enum Data<'a> {
    F32(&'a [f32]),
    I64(&'a [i64]),
}

/// Write tensors to a new safetensors file atomically: a temporary file of a unique name next to
/// it, linked into place at the end only if nothing is there (an existing file, the user's
/// `X.partial` included, is never replaced or deleted), so a failure leaves no partial output.
pub fn dump(path: &Path, tensors: &[(&str, Data, Vec<usize>)]) -> Result<(), String> {
    use safetensors::tensor::{Dtype, TensorView};
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, d, shape)| match d {
            Data::F32(v) => {
                (n.to_string(), Dtype::F32, shape.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
            Data::I64(v) => {
                (n.to_string(), Dtype::I64, shape.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, d, s, b)| Ok((n.clone(), TensorView::new(*d, s.clone(), b).map_err(|e| format!("{n}: {e:?}"))?)))
        .collect::<Result<_, String>>()?;
    let bytes = safetensors::serialize(views, None).map_err(|e| format!("cannot write {}: {e:?}", path.display()))?;
    // A temporary file of a unique name (never an existing one of the user's), linked into place
    // only if nothing is there; removed on any failure.
    let fail = |e: std::io::Error| format!("cannot write {}: {e}", path.display());
    let (tmp, mut file) = worldtokens_loader::files::TempFile::beside(path).map_err(fail)?;
    use std::io::Write;
    file.write_all(&bytes).and_then(|()| file.sync_all()).map_err(fail)?;
    drop(file);
    tmp.persist_new(path).map_err(fail)
}
