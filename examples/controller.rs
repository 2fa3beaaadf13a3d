//! A robot controller loop: a policy compiled once, then run on its own thread at a fixed control
//! rate, one action chunk per period, reporting the latency of every step and each missed deadline.
//!
//!     cargo run --release --example controller -- [--model PATH] [--hz 5] [--steps 20]
//!
//! Without `--model` it synthesizes the `tiny` random-weight preset into a temporary folder (the
//! actions then mean nothing) and feeds the two bundled sample photos as camera views; a real
//! controller would grab its camera frames and robot state where `observe` is.

use std::path::PathBuf;
use std::time::{Duration, Instant};
use worldtokens::engine::{DType, DeviceOptions, Engine};
use worldtokens::loader::writer::StoreDtype;
use worldtokens::models::policy::{CompileOptions, Observation, Policy};
use worldtokens::models::tools::presets::{preset, sample_views, synth_package, SAMPLE_INSTRUCTION};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let hz: f64 = arg("--hz").map(|v| v.parse()).transpose()?.unwrap_or(5.0);
    let steps: usize = arg("--steps").map(|v| v.parse()).transpose()?.unwrap_or(20);
    if !(hz.is_finite() && hz > 0.0) || steps == 0 {
        return Err("--hz must be a positive rate and --steps at least 1".into());
    }
    let synthesized = arg("--model").is_none();
    let model = match arg("--model") {
        Some(m) => PathBuf::from(m),
        None => {
            let dir = std::env::temp_dir().join(format!("worldtokens-controller-{}", std::process::id()));
            synth_package(&preset("tiny")?, &dir, 0, StoreDtype::BF16, &mut |_, _| {})?;
            println!("no --model: the `tiny` preset with RANDOM weights ({})", dir.display());
            dir
        }
    };
    let period = Duration::from_secs_f64(1.0 / hz);
    let folder = model.clone();
    // The controller thread owns the engine and the compiled policy; nothing is allocated per step.
    let controller = std::thread::spawn(move || -> Result<(Vec<f64>, usize), String> {
        let e = Engine::new(&DeviceOptions::default()).map_err(|e| e.to_string())?;
        println!("adapter: {}", e.gpu.describe());
        let policy = Policy::load(&e, &model, DType::BF16).map_err(|e| e.to_string())?;
        let views = sample_views();
        let sizes: Vec<(usize, usize)> = views.iter().map(|v| (v.width, v.height)).collect();
        let state_dim = policy.config().action_head.state_dim;
        let opts = CompileOptions { with_state: state_dim > 0, ..CompileOptions::new(&sizes) };
        let mut step = policy.compile(&e, &opts).map_err(|e| e.to_string())?;
        let state = vec![0.0f32; state_dim];
        let observe = || Observation {
            images: &views,
            instruction: SAMPLE_INSTRUCTION,
            state: (state_dim > 0).then_some(&state[..]),
            noise: None,
            prefix: None,
        };
        step.act(&e, &observe()).map_err(|e| e.to_string())?; // warm-up: first-use shader compilation
        let (mut latencies, mut missed) = (Vec::new(), 0);
        // Step k is released at `release` and must finish within one period.
        let mut release = Instant::now();
        for k in 0..steps {
            let deadline = release + period;
            let t = Instant::now();
            let chunk = step.act(&e, &observe()).map_err(|e| e.to_string())?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            latencies.push(ms);
            let late = Instant::now() > deadline;
            if late {
                missed += 1;
            }
            println!(
                "step {k:>3}: {ms:>7.1} ms{}  first action {:?}",
                if late { "  MISSED DEADLINE" } else { "" },
                &chunk.actions[..chunk.action_dim].iter().map(|v| (v * 1e3).round() / 1e3).collect::<Vec<_>>()
            );
            // The next release; after a miss, the next period boundary still ahead (no burst of
            // catch-up steps on stale observations).
            release = deadline;
            let now = Instant::now();
            while release < now {
                release += period;
            }
            std::thread::sleep(release - now);
        }
        Ok((latencies, missed))
    });
    let result = controller.join().map_err(|_| "the controller thread panicked")?;
    if synthesized {
        let _ = std::fs::remove_dir_all(&folder);
    }
    let (mut lat, missed) = result?;
    lat.sort_by(f64::total_cmp);
    println!(
        "{steps} steps at {hz} Hz ({:.0} ms period): median {:.1} ms, max {:.1} ms, {missed} missed deadline(s)",
        period.as_secs_f64() * 1e3,
        lat[lat.len() / 2],
        lat[lat.len() - 1]
    );
    Ok(())
}
