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

/// Heavy-tailed weights: a `fraction` of every matrix's input channels (columns) scaled by
/// `scale`, as trained language models' outlier channels are (random weights have no outliers
/// and flatter the error of quantization).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outliers {
    pub fraction: f32,
    pub scale: f32,
}

impl Outliers {
    /// 0.5% of the input channels ×20.
    pub const LLM_LIKE: Outliers = Outliers { fraction: 0.005, scale: 20.0 };
}

/// Write a safetensors file with every tensor of `manifest` filled with seeded random values.
/// `written(bytes)` is called after each tensor.
pub fn random_checkpoint(
    path: &Path,
    manifest: &[WeightSpec],
    dtype: StoreDtype,
    seed: u64,
    written: &mut dyn FnMut(usize),
) -> Result<()> {
    random_checkpoint_with(path, manifest, dtype, seed, None, written)
}

/// [`random_checkpoint`] with optional outlier input channels in every matrix.
pub fn random_checkpoint_with(
    path: &Path,
    manifest: &[WeightSpec],
    dtype: StoreDtype,
    seed: u64,
    outliers: Option<Outliers>,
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
            let mut v: Vec<f32> = (0..n).map(|_| a * rng.uniform()).collect();
            if let Some(o) = outliers {
                // The same channels in every row: a column is an outlier when its seeded draw
                // falls below the fraction.
                let mut pick = SplitMix64::new(seed ^ n as u64);
                let columns: Vec<bool> = (0..fan_in).map(|_| (pick.uniform() + 1.0) / 2.0 < o.fraction).collect();
                for row in v.chunks_mut(fan_in) {
                    row.iter_mut().zip(&columns).filter(|(_, &c)| c).for_each(|(x, _)| *x *= o.scale);
                }
            }
            v
        };
        w.write_next(&values)?;
        written(n * dtype.bytes());
    }
    w.finish()?;
    Ok(())
}
