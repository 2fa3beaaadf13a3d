//! Qwen3-VL latency at the deployed 2B geometry: two 224×224 views (→ 2 × 256 patches, 128 image
//! tokens) and a 20-token instruction (S = 160), random bf16 weights in the real layout
//! (synthesized once into target/bench-models/), vision tower and language model in one graph,
//! split by GPU timestamps. Not criterion: one step takes over a minute on lavapipe.
//!
//!   cargo bench --bench vlm          (WORLDTOKENS_BENCH_ITERS=N timed runs after one warm-up, default 2)

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use worldtokens::engine::{DType, DeviceOptions, Engine};
use worldtokens::loader::writer::StoreDtype;
use worldtokens::loader::{Checkpoint, Qwen3VlConfig};
use worldtokens::models::qwen3vl::{manifest::manifest, positions, Text, Vision, VisionFeatures};
use worldtokens::models::tools::synth::random_checkpoint;

fn main() {
    let cfg = Qwen3VlConfig::qwen3_vl_2b();
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/bench-models/qwen3vl-2b-random");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("model.safetensors");
    if !file.exists() {
        let t = Instant::now();
        random_checkpoint(&file, &manifest(&cfg).unwrap(), StoreDtype::BF16, 1, &mut |_| {}).unwrap();
        eprintln!("synthesized {} in {:.1} s (random weights)", file.display(), t.elapsed().as_secs_f64());
    }
    let software = std::env::var("WORLDTOKENS_BENCH_SOFTWARE").is_ok_and(|v| v != "0");
    let e = Engine::new(&DeviceOptions { software, ..Default::default() }).unwrap();
    eprintln!("adapter: {}", e.gpu.describe());
    let t = Instant::now();
    let ck = Arc::new(Checkpoint::open(&file).unwrap());
    let vision = Vision::load(&e, &ck, &cfg.vision, DType::BF16).unwrap();
    let text = Text::load(&e, ck.clone(), &cfg.text, DType::BF16).unwrap();
    let load_s = t.elapsed().as_secs_f64();

    // The two-view prompt layout of docs/REFERENCE.md §4.2 with a 20-token instruction.
    let grids = [[1, 16, 16], [1, 16, 16]];
    let (pad, vs, ve) = (cfg.image_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id);
    let mut ids: Vec<u32> = vec![151644, 872, 198];
    for _ in 0..2 {
        ids.push(vs);
        ids.extend(std::iter::repeat_n(pad, 64));
        ids.push(ve);
    }
    ids.extend((0..20).map(|i| 1000 + i));
    ids.extend([151645, 198, 151644, 77091, 198]);
    let slots: Vec<usize> = ids.iter().enumerate().filter(|(_, &t)| t == pad).map(|(i, _)| i).collect();
    let pos = positions::position_ids(&ids, pad, &grids, 2).unwrap();

    let t = Instant::now();
    let mut rec = e.recorder();
    let vio = vision.record(&mut rec, &grids).unwrap();
    let feats = VisionFeatures { image_embeds: &vio.image_embeds, deepstack: &vio.deepstack, positions: &slots };
    let tio = text.record(&mut rec, ids.len(), Some(feats), false, None).unwrap();
    rec.output(&tio.hidden_prenorm).unwrap();
    let graph = rec.finish().unwrap();
    let build_s = t.elapsed().as_secs_f64();
    e.write(&vio.pixel_values, &vec![0.1; vio.pixel_values.len()]).unwrap();
    e.write(&tio.embeds, &text.embed(&ids).unwrap()).unwrap();
    let (cos, sin) = positions::mrope_tables(&pos, &cfg.text);
    e.write(&tio.rope_cos, &cos).unwrap();
    e.write(&tio.rope_sin, &sin).unwrap();

    let iters: usize = std::env::var("WORLDTOKENS_BENCH_ITERS").ok().and_then(|s| s.parse().ok()).unwrap_or(2);
    let first = graph.run().unwrap();
    let mut runs = Vec::new();
    for _ in 0..iters {
        runs.push(graph.run().unwrap());
    }
    runs.sort_by(|a, b| a.wall_ms.total_cmp(&b.wall_ms));
    let med = &runs[runs.len() / 2];
    // FLOPs of the GEMMs (2·M·K·N), the work that dominates.
    let n = 512.0;
    let v = &cfg.vision;
    let vis = v.depth as f64 * 2.0 * n * (v.hidden_size as f64) * (3.0 * 1024.0 + 1024.0 + 2.0 * 4096.0)
        + 2.0 * n * 1536.0 * 1024.0
        + 4.0 * 2.0 * (n / 4.0) * 4096.0 * (4096.0 + 2048.0);
    let s = ids.len() as f64;
    let lm = 28.0 * 2.0 * s * 2048.0 * (2048.0 + 1024.0 + 1024.0 + 2048.0 + 3.0 * 6144.0);
    println!("adapter: {}", e.gpu.describe());
    println!("weights bf16 (random), S = {} tokens, 2 × 224² views (512 patches)", ids.len());
    println!("load {load_s:.1} s, graph build {build_s:.2} s, first run {:.1} s", first.wall_ms / 1e3);
    println!("median of {iters}: {:.1} s wall", med.wall_ms / 1e3);
    for (name, ms) in &med.gpu_ms {
        let flops = if name == "vision" { vis } else { lm };
        println!("  {name}: {:.1} s GPU, {:.1} GFLOPS (GEMM FLOPs {:.0} G)", ms / 1e3, flops / (ms * 1e6), flops / 1e9);
    }
}
