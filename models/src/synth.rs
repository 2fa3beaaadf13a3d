//! Random-weight checkpoints in the real layout and key names, for benchmarks and tests where
//! real weights cannot be downloaded. Values are seeded and of a healthy scale (norm weights near
//! 1, matrices uniform with variance 1/fan_in), so activations stay finite through deep stacks.
//! They are random: nothing computed from them means anything.

use crate::error::Result;
use std::path::Path;
use worldtokens_loader::package::RANDOM_WEIGHTS;
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};

/// The next value of a splitmix64 stream: small, seedable, and the same on every platform.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e3779b97f4a7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// splitmix64 → uniform f32 in [-1, 1).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f32 {
        (splitmix64(&mut self.0) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

/// Write a safetensors file with every tensor of `manifest` filled with seeded random values.
/// `written(bytes)` is called after each tensor.
pub fn random_checkpoint(
    path: &Path,
    manifest: &[(String, Vec<usize>)],
    dtype: StoreDtype,
    seed: u64,
    written: &mut dyn FnMut(usize),
) -> Result<()> {
    let specs: Vec<Spec> = manifest.iter().map(|(n, s)| Spec { name: n.clone(), shape: s.clone(), dtype }).collect();
    let marker = format!("{RANDOM_WEIGHTS})");
    let mut w = Writer::create(path, specs, &[("format", "pt"), ("worldtokens", &marker)])?;
    let mut rng = Rng(seed);
    for (name, shape) in manifest {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if shape.len() == 1 {
            // Norm weights near 1 (every norm's key has `norm` in it), biases near 0.
            let base = if name.contains("norm") && name.ends_with(".weight") { 1.0 } else { 0.0 };
            (0..n).map(|_| base + 0.02 * rng.next()).collect()
        } else {
            let fan_in: usize = shape[1..].iter().product();
            let a = (3.0 / fan_in as f32).sqrt();
            (0..n).map(|_| a * rng.next()).collect()
        };
        w.write_next(&values)?;
        written(n * dtype.bytes());
    }
    w.finish()?;
    Ok(())
}
