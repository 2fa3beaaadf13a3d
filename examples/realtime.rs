//! Real-time chunking in a robot loop: one action per control period from the current chunk, the
//! next chunk computed on the policy's device thread meanwhile and guided towards what the
//! current one still plans (docs/REFERENCE.md §9.5), the inference delay measured in periods.
//! Python has the same loop as `worldtokens.RealTimeController`.
//!
//!     cargo run --release --example realtime -- [--model PATH] [--hz 10] [--periods 40] [--execute 4] [--plain]
//!
//! Without `--model` it synthesizes the `tiny` random-weight preset and feeds the bundled sample
//! photos; a real controller reads its cameras and state where `observe` is, and sends each action
//! to the robot where `execute` is. At the end it prints, over the chunk switches, the largest
//! difference between the new chunk's rows for the periods that passed while it was computed and
//! the actions the robot executed in them (what guidance makes small), and between the new chunk's
//! first action and what the old chunk planned for that period (the jump a switch makes), and the
//! periods whose chunk ran out (`--plain` requests unguided chunks, to compare).

use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use worldtokens::engine::DeviceOptions;
use worldtokens::loader::writer::StoreDtype;
use worldtokens::models::tools::presets::{preset, sample_views, synth_package, SAMPLE_INSTRUCTION};
use worldtokens::runtime::{Options, Prefix, Reply, Request, Runner, State};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

/// A chunk being computed: its answer, and the period it was asked in.
struct InFlight {
    answer: mpsc::Receiver<worldtokens::runtime::Result<Reply>>,
    asked: usize,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let hz: f64 = arg("--hz").map(|v| v.parse()).transpose()?.unwrap_or(10.0);
    let periods: usize = arg("--periods").map(|v| v.parse()).transpose()?.unwrap_or(40);
    let execute: usize = arg("--execute").map(|v| v.parse()).transpose()?.unwrap_or(4);
    let guided = !std::env::args().any(|a| a == "--plain");
    if !(hz.is_finite() && hz > 0.0) || periods == 0 {
        return Err("--hz must be a positive rate and --periods at least 1".into());
    }
    let model = match arg("--model") {
        Some(m) => PathBuf::from(m),
        None => {
            let dir = std::env::temp_dir().join(format!("worldtokens-realtime-{}", std::process::id()));
            synth_package(&preset("tiny")?, &dir, 0, StoreDtype::BF16, &mut |_, _| {})?;
            println!("no --model: the `tiny` preset with RANDOM weights ({})", dir.display());
            dir
        }
    };
    let runner = Runner::start(Options::new(DeviceOptions::default(), model))?;
    let (h, a, state_dim) = (runner.metadata.action_horizon, runner.metadata.action_dim, runner.metadata.state_dim);
    if execute == 0 || execute > h {
        return Err(format!("--execute must be 1 to {h} (the chunk's rows)").into());
    }
    let views = sample_views();
    // What the robot sees and knows at period `t` (here: the sample views, a slowly moving state).
    let observe = |t: usize| Request {
        state: if state_dim > 0 { State::Given(vec![0.01 * t as f32; state_dim]) } else { State::Absent },
        seed: Some(t as u64),
        ..Request::new(views.clone(), SAMPLE_INSTRUCTION)
    };
    // Compile both steps (plain and guided) before the loop starts: not in a control period.
    let mut warm = observe(0);
    let first = runner.act(warm.clone())?.chunk.actions;
    warm.prefix = Some(Prefix::new(first[execute * a..].to_vec(), vec![h - execute, a]));
    runner.act(warm)?;

    let period = Duration::from_secs_f64(1.0 / hz);
    let (mut chunk, mut row) = (first, 0usize);
    let (mut pending, mut delays, mut misses) = (None::<InFlight>, vec![1usize], 0usize);
    let mut executed = Vec::<Vec<f32>>::new();
    let (mut prefix_err, mut plan_jump, mut switches) = (0.0f32, 0.0f32, 0usize);
    let diff = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    let start = Instant::now();
    for t in 1..=periods {
        // The next chunk arrived: its first rows are for the periods that passed since it was asked.
        if let Some(p) = &pending {
            if let Ok(answer) = p.answer.try_recv() {
                let elapsed = t - p.asked;
                delays.push(elapsed);
                let new = answer?.chunk.actions;
                for i in 0..elapsed.min(h) {
                    prefix_err = prefix_err.max(diff(&new[i * a..(i + 1) * a], &executed[p.asked - 1 + i]));
                }
                if row < h && elapsed < h {
                    plan_jump =
                        plan_jump.max(diff(&new[elapsed * a..(elapsed + 1) * a], &chunk[row * a..(row + 1) * a]));
                }
                (chunk, row) = (new, elapsed.min(h));
                switches += 1;
                pending = None;
            }
        }
        if pending.is_none() && row >= execute {
            let mut req = observe(t);
            if guided && row < h {
                // d: the longest of the last three measured delays; P: the rows the method guides.
                let d = *delays.iter().rev().take(3).max().unwrap_or(&1);
                let prefix_rows = h - row;
                req.prefix = Some(Prefix {
                    delay: d,
                    horizon: Some(prefix_rows.min(h - execute)),
                    ..Prefix::new(chunk[row * a..].to_vec(), vec![prefix_rows, a])
                });
            }
            pending = Some(InFlight { answer: runner.submit(req)?, asked: t });
        }
        let action = if row < h {
            row += 1;
            chunk[(row - 1) * a..row * a].to_vec()
        } else {
            misses += 1;
            chunk[(h - 1) * a..].to_vec()
        };
        executed.push(action); // execute(action): send it to the robot here
        let next = start + period * t as u32;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    println!(
        "{} chunks at {hz} Hz ({}): delays {:?} periods, {misses} missed periods",
        switches + 1,
        if guided { "guided" } else { "plain" },
        &delays[1..]
    );
    println!(
        "at the switches: new rows vs the actions executed meanwhile {prefix_err:.4}, first new action vs the old plan {plan_jump:.4}"
    );
    runner.close();
    Ok(())
}
