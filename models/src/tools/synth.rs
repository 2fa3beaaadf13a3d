//! Random-weight checkpoints in the real layout and key names, for benchmarks and tests where
//! real weights cannot be downloaded. Values are seeded and of a healthy scale (norm weights near
//! 1, matrices uniform with variance 1/fan_in), so activations stay finite through deep stacks.
//! They are random: nothing computed from them means anything.

use crate::error::Result;
use crate::layers::WeightSpec;
use std::path::Path;
use worldtokens_engine::rng::SplitMix64;
use worldtokens_loader::package::RANDOM_WEIGHTS;
use worldtokens_loader::writer::{Spec, StoreDtype, Writer};

/// Write a safetensors file with every tensor of `manifest` filled with seeded random values.
/// `written(bytes)` is called after each tensor.
pub fn random_checkpoint(
    path: &Path,
    manifest: &[WeightSpec],
    dtype: StoreDtype,
    seed: u64,
    written: &mut dyn FnMut(usize),
) -> Result<()> {
    let specs: Vec<Spec> =
        manifest.iter().map(|t| Spec { name: t.key.clone(), shape: t.shape.clone(), dtype }).collect();
    let marker = format!("{RANDOM_WEIGHTS})");
    let mut w = Writer::create(path, specs, &[("format", "pt"), ("worldtokens", &marker)])?;
    let mut rng = SplitMix64::new(seed);
    for WeightSpec { key: name, shape, .. } in manifest {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if shape.len() == 1 {
            // Norm weights near 1 (every norm's key has `norm` in it), biases near 0.
            let base = if name.contains("norm") && name.ends_with(".weight") { 1.0 } else { 0.0 };
            (0..n).map(|_| base + 0.02 * rng.uniform()).collect()
        } else {
            let fan_in: usize = shape[1..].iter().product();
            let a = (3.0 / fan_in as f32).sqrt();
            (0..n).map(|_| a * rng.uniform()).collect()
        };
        w.write_next(&values)?;
        written(n * dtype.bytes());
    }
    w.finish()?;
    Ok(())
}
