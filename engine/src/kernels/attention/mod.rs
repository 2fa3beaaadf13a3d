//! Multi-head attention (self, causal, segmented, cross, grouped-query) with an online softmax:
//! one description, [`Attention`], recorded by [`attention`] (or [`attention_projected`], whose
//! queries are projected from a layer input), and its two kernels: the row kernel (`rows`,
//! shaders/attention.wgsl) and the flash kernel (`flash`, shaders/flash.wgsl) for hardware GPUs.
//! Which one records an attention is the tuning's choice, measured per shape where the adapter
//! allows (`crate::tuner`), unless `Attention::kernel` names one.

mod flash;
mod grad;
mod rows;
mod spec;

pub use flash::FUSED_Q_ROWS;
pub use grad::{attention_grad, AttentionGrads};
pub use spec::{Attention, Mask, QProj, QkPrep, LLVMPIPE_LOOP_LIMIT, MAX_HEAD_DIM};

pub(crate) use flash::KERNEL as FLASH;
pub(crate) use grad::KERNEL as GRAD;
pub(crate) use rows::KERNEL as ROWS;

use crate::choices::Choice;
use crate::engine::Engine;
use crate::error::Result;
use crate::graph::Recorder;
use crate::kernels::support::check;
use crate::rng::SplitMix64;
use crate::tensor::Tensor;
use crate::tuning::{AttentionKernel, AttentionShape};
use spec::{check_args, check_split};

/// Record `o = softmax(q·kᵀ·scale + mask)·v` per head. q: (Sq, heads·D), k and v: (Skv, kv_heads·D),
/// o: (Sq, heads·D); any may be column views of fused projections. The engine's tuning picks the
/// kernel (the flash kernel on hardware adapters, attention.wgsl on software ones) unless
/// `a.kernel` names one; a flash kernel may split the keys in 2, 4 or 8 runs (`split`), each
/// walked by its own workgroups, and a combine pass merges their partial softmax sums.
pub fn attention(rec: &mut Recorder, a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    check_args(a, q, k, v, o)?;
    match kernel(rec, a, q, k)? {
        AttentionKernel::Flash { split } => flash::record(rec, a, q, k, v, o, split),
        AttentionKernel::Rows => rows::record_rows(rec, a, q, k, v, o),
    }
}

/// The kernel that records `a`: the one it names, else the tuner's choice for its shape, else the
/// fixed table's (`Tuning::flash`, unsplit).
fn kernel(rec: &Recorder, a: &Attention, q: &Tensor, k: &Tensor) -> Result<AttentionKernel> {
    if let Some(kernel) = a.kernel {
        if let AttentionKernel::Flash { split } = kernel {
            check_split(split)?;
        }
        return Ok(kernel);
    }
    let fixed = if rec.engine().tuning.flash { AttentionKernel::Flash { split: 0 } } else { AttentionKernel::Rows };
    let shape = AttentionShape {
        sq: q.rows(),
        skv: k.rows(),
        heads: a.heads,
        kv_heads: a.kv_heads,
        head_dim: a.head_dim,
        causal: a.mask.causal.is_some(),
    };
    let engine = rec.engine();
    crate::tuner::choose(engine, shape, fixed, |_| true, || measure(engine, shape, fixed))
}

/// Record attention whose queries are projected from `proj.x` (see [`QProj`]): inside the flash
/// kernel where it records the attention and can (few query rows, a weightless LayerNorm, no
/// causal mask or q/k preparation), else as a GEMM (its norm fused) into `proj.q`, then
/// attention.
pub fn attention_projected(
    rec: &mut Recorder,
    a: &Attention,
    proj: &QProj,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
) -> Result<()> {
    check_args(a, proj.q, k, v, o)?;
    check(
        proj.weight.rows() == a.heads * a.head_dim
            && proj.weight.cols() == proj.x.cols()
            && proj.x.rows() == proj.q.rows(),
        || {
            format!(
                "attention: q projection `{}` {:?} must map `{}` {:?} to {}·{} columns",
                proj.weight.name(),
                proj.weight.shape(),
                proj.x.name(),
                proj.x.shape(),
                a.heads,
                a.head_dim
            )
        },
    )?;
    let split = match a.kernel {
        Some(AttentionKernel::Flash { split }) => {
            check_split(split)?;
            Some(split)
        }
        Some(AttentionKernel::Rows) => None,
        // Unsplit: every split's workgroups would project the queries again (the tuner measured
        // the split on attention alone, where it costs nothing of the kind).
        None if flash::fusable(proj) && a.prep.is_none() && a.mask.causal.is_none() => {
            match kernel(rec, a, proj.q, k)? {
                AttentionKernel::Flash { .. } => Some(0),
                AttentionKernel::Rows => None,
            }
        }
        None => None,
    };
    let Some(split) = split else {
        let norm = proj.norm.as_ref().map(|n| (n, proj.flag));
        super::Linear { bias: Some(proj.bias), norm, ..super::Linear::new(proj.x, proj.weight, proj.q) }.record(rec)?;
        return attention(rec, a, proj.q, k, v, o);
    };
    flash::record_projected(rec, a, proj, k, v, o, split)
}

/// Every attention kernel (and key split worth trying) timed at `s` on random inputs and checked
/// against the row kernel to 1e-4 of the largest output.
fn measure(engine: &Engine, s: AttentionShape, fixed: AttentionKernel) -> Result<Choice<AttentionKernel>> {
    let mut kernels = vec![AttentionKernel::Rows, AttentionKernel::Flash { split: 0 }];
    kernels.extend(
        flash::split_candidates(s.sq, s.skv, s.heads, s.head_dim)
            .into_iter()
            .map(|split| AttentionKernel::Flash { split }),
    );
    let candidates: Vec<_> = kernels.iter().map(|&k| (k, k.name(), 1e-4)).collect();
    let mut rng = SplitMix64::new(0x6174_746e ^ (s.sq * 31 + s.skv) as u64);
    let d = s.head_dim;
    let q = engine.upload("tuning q", &[s.sq, s.heads * d], &rng.vec(s.sq * s.heads * d, 1.0))?;
    let k = engine.upload("tuning k", &[s.skv, s.kv_heads * d], &rng.vec(s.skv * s.kv_heads * d, 1.0))?;
    let v = engine.upload("tuning v", &[s.skv, s.kv_heads * d], &rng.vec(s.skv * s.kv_heads * d, 1.0))?;
    let a = Attention {
        heads: s.heads,
        kv_heads: s.kv_heads,
        head_dim: d,
        scale: 1.0 / (d as f32).sqrt(),
        mask: Mask { causal: s.causal.then_some(s.skv.saturating_sub(s.sq)), ..Default::default() },
        prep: None,
        kernel: None,
    };
    let record = |rec: &mut Recorder, kernel: AttentionKernel, o: &Tensor| {
        attention(rec, &Attention { kernel: Some(kernel), ..a }, &q, &k, &v, o)
    };
    crate::tuner::pick(engine, &candidates, fixed, &record, &[s.sq, s.heads * d])
}
