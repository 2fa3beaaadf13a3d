//! `worldtokens tune`: measure the kernel candidates at every shape of a policy on this adapter
//! (the engine's tuner, docs/DESIGN.md "Tuning per adapter"), cache the choices, and bench the
//! tuned policy by the bench protocol, so the shapes tuned are the ones `bench` and a robot at
//! the same view sizes meet (the choices are shown as `kernel_report` writes them).

use crate::bench::{self, BenchArgs};
use clap::Args;
use worldtokens_engine::{Autotune, DeviceOptions};

#[derive(Args)]
pub struct TuneArgs {
    /// Measure every shape again, replacing the cached choices
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    bench: BenchArgs,
}

pub fn run(mut opts: DeviceOptions, a: &TuneArgs) -> Result<(), String> {
    // Explicitly asked, so any adapter with timestamps measures (software ones too).
    opts.autotune = Some(if a.force { Autotune::Force } else { Autotune::On });
    bench::run(&opts, &a.bench, true)
}
