//! A batch of observations through one compiled step (`CompileOptions::batch`,
//! `CompiledPolicy::act_batch`), for both architectures in every test configuration: each row of
//! the batch gives the chunk the same observation gives alone (different views, states, noise
//! and instructions of very different lengths in one batch), a batch smaller than compiled runs
//! on the same graph, and a bad observation is refused by its index before anything runs.
//!
//! Tolerance: `F32_BOUND` (2e-5 of the chunk's RMS), the bound the model tests hold the engine to
//! against the f64 references. A row alone and in a batch are two f32 computations of the same
//! function that differ only in the order of some sums: the GEMMs' row count can change the tiles
//! the engine picks, and the attention kernels walk the keys of a block of query rows from the
//! union of the block's key ranges, so a block that straddles two prompts groups the second
//! prompt's keys differently. Measured at most 1.5e-6 with the row kernels and 5.4e-6 with the
//! hardware kernels (the baseline, whose head reads the language model's output directly), short
//! of the 1e-6 first aimed for; a row that saw another row's tokens, or a padded one, would differ
//! by the rows' own difference, which the test checks is over 1000 times `F32_BOUND` (and 100
//! times the cooperative bound).
//!
//! In the emulated cooperative-matrix configuration the bound is 2e-3, the one `act`'s cooperative
//! test holds that path to: GEMMs of more than 64 rows (`Tuning::tiled_min_rows`) take the tiled
//! path, there with f16 operands, and a batch's stacked rows cross that line where one
//! observation's do not, so the two runs round differently (measured 6.7e-4).

mod common;

use common::package::{baseline_package, package};
use common::{assert_err_over_rms, config_name, each, err_over_rms, tiny_a_views, F32_BOUND};
use worldtokens_engine::DType;
use worldtokens_loader::Rgb8;
use worldtokens_models::policy::{CompileOptions, Observation, Policy};

/// The bound for this configuration (see above).
fn bound(config: &str) -> f64 {
    if config == "cooperative" {
        2e-3
    } else {
        F32_BOUND
    }
}

/// The views with every pixel shifted by a pattern of `k`: the same sizes, other images.
fn other_views(views: &[Rgb8], k: usize) -> Vec<Rgb8> {
    views
        .iter()
        .map(|v| {
            let data = v.data.iter().enumerate().map(|(i, &p)| p.wrapping_add(((i * 7 + k * 31) % 53) as u8)).collect();
            Rgb8::new(v.width, v.height, data).unwrap()
        })
        .collect()
}

fn noise(k: usize, n: usize) -> Vec<f32> {
    (0..n).map(|i| (((i * 37 + k * 101) % 29) as f32 / 14.0) - 1.0).collect()
}

#[test]
fn every_row_of_a_batch_is_the_observation_run_alone() {
    each(|e| {
        for dir in [package("batch"), baseline_package("batch-baseline")] {
            let policy = Policy::load(e, &dir, DType::F32).unwrap();
            let arch = format!("{:?} [{}]", policy.config().architecture, config_name(e));
            let bound = bound(config_name(e));
            let hs = &policy.config().action_head;
            let (chunk, state_dim) = (hs.action_horizon * hs.action_dim, hs.state_dim);
            let (views, sizes) = tiny_a_views();
            let base =
                CompileOptions { max_instruction_tokens: 24, with_state: state_dim > 0, ..CompileOptions::new(&sizes) };
            let mut alone = policy.compile(e, &base).unwrap();
            let mut batched = policy.compile(e, &CompileOptions { batch: 3, ..base.clone() }).unwrap();
            assert_eq!(batched.batch(), 3);

            let view_sets = [views.clone(), other_views(&views, 1), other_views(&views, 2)];
            let instructions = ["", "pick up the red cup and put it on the plate next to the bowl", "go"];
            let states: Vec<Vec<f32>> =
                (0..3).map(|k| (0..state_dim).map(|i| (i as f32 - 2.0) * 0.3 + k as f32 * 0.1).collect()).collect();
            let noises: Vec<Vec<f32>> = (0..3).map(|k| noise(k, chunk)).collect();
            let obs: Vec<Observation> = (0..3)
                .map(|k| Observation {
                    images: &view_sets[k],
                    instruction: instructions[k],
                    state: (state_dim > 0).then_some(&states[k][..]),
                    noise: Some(&noises[k]),
                    prefix: None,
                })
                .collect();
            let want: Vec<Vec<f32>> = obs.iter().map(|o| alone.act(e, o).unwrap().normalized).collect();
            for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                let apart = err_over_rms(&want[a], &want[b]);
                assert!(
                    apart > (1000.0 * F32_BOUND).max(100.0 * bound),
                    "{arch}: rows {a} and {b} differ by only {apart:.1e}"
                );
            }

            let got = batched.act_batch(e, &obs).unwrap();
            assert_eq!(got.len(), 3);
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_err_over_rms(&format!("{arch} batch row {k}"), &g.normalized, w, bound);
            }
            // Fewer observations than compiled: the same graph, the last one repeated and dropped.
            let two = batched.act_batch(e, &obs[1..]).unwrap();
            assert_eq!(two.len(), 2);
            for (k, g) in two.iter().enumerate() {
                assert_err_over_rms(&format!("{arch} batch of 2, row {k}"), &g.normalized, &want[k + 1], bound);
            }
            // A bad observation is refused by its index, and the step stays usable.
            let short = [0.5f32; 1];
            let bad = if state_dim > 0 {
                Observation { state: Some(&short), ..obs[1] }
            } else {
                Observation { noise: Some(&short), ..obs[1] }
            };
            let err = batched.act_batch(e, &[obs[0], bad]).err().unwrap().to_string();
            assert!(err.contains("observation 1: ") && !err.contains("observation 0"), "{arch}: {err}");
            let err = batched.act_batch(e, &[obs[0], obs[1], obs[2], obs[0]]).err().unwrap().to_string();
            assert!(err.contains("4 observations given") && err.contains("1 to 3"), "{arch}: {err}");
            let again = batched.act_batch(e, &obs[..1]).unwrap();
            assert_err_over_rms(&format!("{arch} after an error"), &again[0].normalized, &want[0], bound);
            // A batch of 1 is `act`, and capture stays a batch-1 feature.
            let msg = policy.compile(e, &CompileOptions { batch: 2, capture: true, ..base.clone() }).err().unwrap();
            assert!(msg.to_string().contains("batch 1"), "{msg}");
            std::fs::remove_dir_all(&dir).unwrap();
        }
    });
}
