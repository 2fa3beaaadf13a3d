//! Real-time chunking's inputs (docs/REFERENCE.md §9.5) on the host: the prefix schedules, the
//! guidance weight λ of each flow step, and the buffers a guided flow reads them from
//! (`GuidanceIo`). The flow steps that use them are recorded by `guided.rs`.

use crate::error::{ModelError, Result};
use worldtokens_engine::Tensor;

/// A guided flow's per-request inputs, and each step's correction.
pub struct GuidanceIo {
    /// (H, A) Y: the previous chunk's actions for this chunk's rows, normalized; rows past the
    /// ones given are zero (their weights are).
    pub prefix: Tensor,
    /// (steps·H, A) per flow step k, its rows' weights λ_k·w_i (each row's value in every column):
    /// [`step_weights`].
    pub weights: Tensor,
    /// (H, A) per flow step, λ_k·g: what the step added to the velocity.
    pub corrections: Vec<Tensor>,
}

/// How the guidance weight falls from the executed rows to the prefix horizon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schedule {
    /// The linear ramp, each weight w mapped to w·(eʷ − 1)/(e − 1) (the method's default).
    Exp,
    /// 1 below the delay, falling linearly to 0 at the prefix horizon.
    Linear,
    /// 1 on every row below the prefix horizon.
    Ones,
    /// 1 on the executed rows (below the delay) only.
    Zeros,
}

impl Schedule {
    pub const ALL: [Schedule; 4] = [Schedule::Exp, Schedule::Linear, Schedule::Ones, Schedule::Zeros];

    pub fn name(self) -> &'static str {
        match self {
            Schedule::Exp => "exp",
            Schedule::Linear => "linear",
            Schedule::Ones => "ones",
            Schedule::Zeros => "zeros",
        }
    }

    pub fn parse(s: &str) -> Result<Schedule> {
        Schedule::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| ModelError::Input(format!("unknown prefix schedule `{s}`; use exp, linear, ones or zeros")))
    }
}

/// Each of `rows` rows' guidance weight: 1 below `delay` (the actions that execute while the
/// chunk is computed), 0 from `horizon` on, the schedule's ramp between (docs/REFERENCE.md,
/// "Guided flow"). A delay past the horizon is the horizon.
pub fn prefix_weights(schedule: Schedule, delay: usize, horizon: usize, rows: usize) -> Vec<f64> {
    let d = delay.min(horizon) as f64;
    (0..rows)
        .map(|i| {
            let i_f = i as f64;
            let ramp = ((d - 1.0 - i_f) / (horizon as f64 - d + 1.0) + 1.0).clamp(0.0, 1.0);
            let w = match schedule {
                Schedule::Ones => 1.0,
                Schedule::Zeros => f64::from(u8::from(i_f < d)),
                Schedule::Linear => ramp,
                Schedule::Exp => ramp * ramp.exp_m1() / (std::f64::consts::E - 1.0),
            };
            if i >= horizon {
                0.0
            } else {
                w
            }
        })
        .collect()
}

/// The guidance weight at flow time t: min(β, (1 − t)/t · (t² + (1 − t)²)/(1 − t)²), β at t = 0.
pub fn guidance_weight(t: f64, max_guidance: f64) -> f64 {
    if t <= 0.0 {
        return max_guidance;
    }
    let c = (1.0 - t) / t * (t * t + (1.0 - t).powi(2)) / (1.0 - t).powi(2);
    max_guidance.min(c)
}

/// [`GuidanceIo::weights`]' values: for each of `steps` flow steps (t = k / steps), each of the
/// `rows` rows' λ_k·w_i repeated over `action_dim` columns.
pub fn step_weights(
    schedule: Schedule,
    delay: usize,
    horizon: usize,
    rows: usize,
    action_dim: usize,
    steps: usize,
    max_guidance: f64,
) -> Vec<f32> {
    let w = prefix_weights(schedule, delay, horizon, rows);
    (0..steps)
        .flat_map(|k| {
            let lambda = guidance_weight(k as f64 / steps as f64, max_guidance);
            w.iter().flat_map(move |wi| std::iter::repeat_n((lambda * wi) as f32, action_dim))
        })
        .collect()
}
