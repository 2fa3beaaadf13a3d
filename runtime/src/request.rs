//! One observation to act on, with one meaning of each field whichever front end it came
//! through, and the one place its fields are checked against the policy.

use crate::error::{Error, Field, Result};
use crate::metadata::Metadata;
use worldtokens_loader::Rgb8;
pub use worldtokens_models::policy::Schedule;

/// One control step's input.
#[derive(Clone, Debug)]
pub struct Request {
    /// One view per camera, in the policy's camera order.
    pub images: Vec<Rgb8>,
    pub instruction: String,
    pub state: State,
    /// Explicit initial noise; `None`: the noise of `seed` when there is one, else the step's own
    /// seeded stream (each step of a compiled step draws on).
    pub noise: Option<Noise>,
    /// The initial noise `models::policy::seeded_noise(seed)`: the same numbers from `act --seed`,
    /// a server request, Python's `seed=` and the C ABI.
    pub seed: Option<u64>,
    /// The dataset whose statistics un-normalize the actions (`None`: the package's default).
    pub unnorm_key: Option<String>,
    /// Also return what the heads were fed (`Reply::capture`; for `act --dump`).
    pub capture: bool,
    /// Real-time chunking: guide the chunk towards the previous chunk's plan.
    pub prefix: Option<Prefix>,
}

/// Real-time chunking's inputs (docs/REFERENCE.md §9.5), as a client gives them.
#[derive(Clone, Debug, PartialEq)]
pub struct Prefix {
    /// What the previous chunk planned for this chunk's first K rows, in robot units (of the
    /// request's dataset), shaped (K, A) or (1, K, A).
    pub actions: Vec<f32>,
    pub shape: Vec<usize>,
    /// d: the actions that execute before this chunk arrives.
    pub delay: usize,
    /// P: rows from P on are not guided; `None`: K, every row given.
    pub horizon: Option<usize>,
    pub schedule: Schedule,
    /// β, the largest guidance weight.
    pub max_guidance: f32,
}

impl Prefix {
    /// The method's defaults around these actions: delay 0, every row given guided, the `exp`
    /// schedule, β = 5.
    pub fn new(actions: Vec<f32>, shape: Vec<usize>) -> Prefix {
        Prefix { actions, shape, delay: 0, horizon: None, schedule: Schedule::Exp, max_guidance: 5.0 }
    }

    /// K, the rows given.
    pub fn rows(&self) -> usize {
        self.shape.iter().rev().nth(1).copied().unwrap_or(0)
    }
}

/// The robot state of a request.
#[derive(Clone, Debug, PartialEq)]
pub enum State {
    /// `state_dim` values.
    Given(Vec<f32>),
    /// None given: an error for a policy with a state encoder.
    Absent,
    /// Run a policy with a state encoder without its state token (only meaningful if it was
    /// trained to work without one; otherwise its actions are plausible but wrong).
    Skipped,
}

/// Initial noise as the client shaped it: (H, A), or (1, H, A).
#[derive(Clone, Debug, PartialEq)]
pub struct Noise {
    pub values: Vec<f32>,
    pub shape: Vec<usize>,
}

impl Request {
    /// The views and instruction, with no state, the step's own noise, the default dataset.
    pub fn new(images: Vec<Rgb8>, instruction: impl Into<String>) -> Request {
        Request {
            images,
            instruction: instruction.into(),
            state: State::Absent,
            noise: None,
            seed: None,
            unnorm_key: None,
            capture: false,
            prefix: None,
        }
    }

    /// Whether the step runs with a state token.
    pub(crate) fn with_state(&self) -> bool {
        matches!(self.state, State::Given(_))
    }

    /// Every field against the policy, before anything runs: a view per camera, an instruction
    /// short enough to be worth tokenizing, the state its encoder takes, noise of the chunk's
    /// shape exactly, a dataset the statistics have. (The views' sizes and the instruction's
    /// token count are checked where the step is compiled and the prompt built.)
    pub fn check(&self, m: &Metadata) -> Result<()> {
        if self.images.len() != m.cameras.len() {
            return Err(Error::invalid(
                Field::Images,
                format!(
                    "{} images given; the policy has {} cameras ({}), one view each in that order",
                    self.images.len(),
                    m.cameras.len(),
                    m.cameras.join(", ")
                ),
            ));
        }
        if self.instruction.len() > m.max_instruction_bytes {
            return Err(Error::invalid(
                Field::Instruction,
                format!(
                    "the instruction is {} bytes; the compiled step takes at most {} tokens, which no text over {} \
                     bytes fits (shorten it, or compile with a larger maximum instruction length)",
                    self.instruction.len(),
                    m.max_instruction_tokens,
                    m.max_instruction_bytes
                ),
            ));
        }
        self.check_state(m)?;
        if let Some(n) = &self.noise {
            check_noise(n, m.action_horizon, m.action_dim)?;
        }
        if let Some(p) = &self.prefix {
            check_prefix(p, m.action_horizon, m.action_dim)?;
        }
        if let Some(key) = &self.unnorm_key {
            if !m.datasets.is_empty() && !m.datasets.contains(key) {
                return Err(Error::invalid(
                    Field::UnnormKey,
                    format!("unnorm_key `{key}` is not a dataset of the statistics ({})", m.datasets.join(", ")),
                ));
            }
        }
        Ok(())
    }

    fn check_state(&self, m: &Metadata) -> Result<()> {
        let d = m.state_dim;
        match &self.state {
            State::Given(_) if d == 0 => Err(Error::invalid(
                Field::State,
                "a state was given but the policy has no state encoder (action_head.state_dim = 0)",
            )),
            State::Given(s) if s.len() != d => Err(Error::invalid(
                Field::State,
                format!("the state has {} values; the policy's state encoder takes {d}", s.len()),
            )),
            State::Given(s) if s.iter().any(|v| !v.is_finite()) => {
                Err(Error::invalid(Field::State, "the state contains NaN or infinity"))
            }
            State::Absent if d > 0 => Err(Error::invalid(
                Field::State,
                format!(
                    "the policy needs a state of {d} values with every observation (its state encoder, \
                     policy_config.json action_head.state_dim)"
                ),
            )),
            _ => Ok(()),
        }
    }
}

/// A prefix of (K, A) (or (1, K, A)) finite values with 1 ≤ K ≤ H, a horizon within its rows and a
/// finite, non-negative β.
fn check_prefix(p: &Prefix, horizon: usize, dim: usize) -> Result<()> {
    let shape = p.shape.as_slice();
    let k = p.rows();
    let shaped = matches!(shape, [_, a] | [1, _, a] if *a == dim);
    if !shaped || k == 0 || k > horizon || p.actions.len() != k * dim {
        let hint = if shape.len() == 2 && shape[0] == dim && shape[1] != dim { " (it looks transposed)" } else { "" };
        return Err(Error::invalid(
            Field::Prefix,
            format!(
                "the previous actions must be [K, {dim}] (rows × action_dim) with 1 ≤ K ≤ {horizon} (the chunk's \
                 rows), but they have shape {shape:?} and {} values{hint}",
                p.actions.len()
            ),
        ));
    }
    if p.actions.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(Field::Prefix, "the previous actions contain NaN or infinity"));
    }
    if let Some(h) = p.horizon {
        if h > k {
            return Err(Error::invalid(
                Field::PrefixHorizon,
                format!("the prefix horizon is {h} but only {k} previous actions were given; it must be at most {k}"),
            ));
        }
    }
    if !p.max_guidance.is_finite() || p.max_guidance < 0.0 {
        return Err(Error::invalid(
            Field::MaxGuidance,
            format!("the maximum guidance weight is {}; it must be finite and at least 0", p.max_guidance),
        ));
    }
    Ok(())
}

/// The noise must have the chunk's shape exactly: (H, A) or (1, H, A). A transposed (A, H) array
/// has as many values and would silently be read in the wrong order.
fn check_noise(n: &Noise, horizon: usize, dim: usize) -> Result<()> {
    let shape = n.shape.as_slice();
    if shape != [horizon, dim] && shape != [1, horizon, dim] {
        let hint = if shape == [dim, horizon] { " (it looks transposed)" } else { "" };
        return Err(Error::invalid(
            Field::Noise,
            format!(
                "the noise must be [{horizon}, {dim}] (action_horizon × action_dim; [1, {horizon}, {dim}] is \
                 accepted too), but it has shape {shape:?}{hint}"
            ),
        ));
    }
    if n.values.len() != horizon * dim {
        return Err(Error::invalid(
            Field::Noise,
            format!("the noise has {} values for its shape {shape:?}", n.values.len()),
        ));
    }
    if n.values.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(Field::Noise, "the noise contains NaN or infinity"));
    }
    Ok(())
}
