//! What every attention kernel shares: the description ([`Attention`]: heads, masks, the q/k
//! preparation, a forced kernel; [`QProj`]: queries projected inside the kernel), the checks of
//! its arguments, the mask bindings, the head_dim buckets and llvmpipe's loop limit.

use crate::error::Result;
use crate::graph::Recorder;
use crate::kernels::norm::{FiniteFlag, Norm};
use crate::kernels::support::{check, f32_only};
use crate::tensor::{DType, Tensor};
use crate::tuning::{AttentionKernel, SPLITS};

/// The largest head_dim the kernel accepts (the World Adapter's 2048 / 8 heads).
pub const MAX_HEAD_DIM: usize = 256;

/// Which keys each query row may see.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mask<'a> {
    /// Query row i sees keys up to i + causal_shift (inclusive).
    pub causal: Option<usize>,
    /// Key range [lo, hi) per query row, e.g. from [`Mask::segments`] (one image per segment).
    pub ranges: Option<&'a [(usize, usize)]>,
    /// u32 per key, 0 = padding: key-padding mask.
    pub key_mask: Option<&'a Tensor>,
}

impl Mask<'_> {
    /// Per-row key ranges for consecutive segments of these lengths: each row sees only its own
    /// segment (bidirectionally).
    pub fn segments(lengths: &[usize]) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        let mut lo = 0;
        for &len in lengths {
            out.extend(std::iter::repeat_n((lo, lo + len), len));
            lo += len;
        }
        out
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Attention<'a> {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// Usually 1/√head_dim.
    pub scale: f32,
    pub mask: Mask<'a>,
    /// What q and k go through before the scores, if anything.
    pub prep: Option<QkPrep<'a>>,
    /// The kernel, whatever the tuning would choose (tests, benchmarks, the tuner); `None`: the
    /// engine's choice for the shape (the flash kernel on hardware adapters, attention.wgsl on
    /// software ones, or what the tuner measured).
    pub kernel: Option<AttentionKernel>,
}

/// The per-head norm and rotary embedding of q and k before the scores (the text model's q_norm,
/// k_norm and MRoPE; the vision tower's 2-D RoPE), for self-attention (query row i and key row i
/// are the same position, row i of the tables). The flash kernel applies them as it stages q and
/// k; otherwise they are recorded first, in place, as one [`crate::kernels::rope_normed`] (or
/// [`crate::kernels::rope`]) dispatch over `qk`, the adjacent q | k columns the q and k views lie in.
#[derive(Clone, Copy, Debug)]
pub struct QkPrep<'a> {
    pub qk: &'a Tensor,
    /// (rows, head_dim / 2) angle tables.
    pub cos: &'a Tensor,
    pub sin: &'a Tensor,
    /// Per-head RMSNorm weights (q heads, then k heads), when there is one.
    pub norm: Option<crate::kernels::rope::HeadNorm<'a>>,
}

/// Queries projected inside the attention kernel: `q = norm(x)·W_qᵀ + b_q`, `norm` raising `flag`
/// on a non-finite row. The flash kernel fuses the projection when there are few query rows (at
/// most [`FUSED_Q_ROWS`]: the DiT's cross-attention; with more, each query block would re-read
/// W_q) and the norm is a LayerNorm without weights (AdaLN-modulated or not); otherwise the
/// projection is one GEMM (its norm fused) into `q` first.
#[derive(Clone, Copy, Debug)]
pub struct QProj<'a> {
    pub x: &'a Tensor,
    pub norm: Option<Norm<'a>>,
    pub flag: Option<FiniteFlag<'a>>,
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    /// (rows, heads·D) scratch for the unfused route.
    pub q: &'a Tensor,
}

/// Loop iterations llvmpipe allows one invocation (Mesa's `LP_MAX_TGSI_LOOP_ITERATIONS`).
pub const LLVMPIPE_LOOP_LIMIT: usize = 65535;

/// Whether the engine runs on llvmpipe (whose loop limit the launchers respect).
pub(super) fn on_llvmpipe(rec: &Recorder) -> bool {
    let info = &rec.engine().gpu.info;
    info.device_type == wgpu::DeviceType::Cpu && info.driver.contains("llvmpipe")
}
/// head_dim buckets: private arrays are sized by the bucket, not by the largest head_dim.
pub(super) const D_BUCKETS: [u32; 3] = [64, 128, 256];

pub(super) fn bucket(head_dim: usize) -> u32 {
    D_BUCKETS.into_iter().find(|&b| head_dim as u32 <= b).unwrap_or(MAX_HEAD_DIM as u32)
}

/// Every (head_dim bucket, causal, key ranges, key mask) an attention kernel is specialized for.
pub(super) fn mask_variants() -> impl Iterator<Item = (u32, bool, bool, bool)> {
    let flags = [false, true];
    D_BUCKETS.into_iter().flat_map(move |d| {
        flags.into_iter().flat_map(move |c| flags.into_iter().flat_map(move |r| flags.map(move |m| (d, c, r, m))))
    })
}

/// Bind the mask's key ranges (per row, then the union per block of `block` query rows: the loop
/// bounds of that block's workgroup) at 5 and its key mask at 6, after checking them.
pub(super) fn bind_masks(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    sq: usize,
    skv: usize,
    block: usize,
    bindings: &mut Vec<(u32, crate::graph::View)>,
) -> Result<()> {
    if let Some(r) = a.mask.ranges {
        check(r.len() == sq, || format!("attention: {} key ranges for {sq} query rows", r.len()))?;
        check(r.iter().all(|&(lo, hi)| lo <= hi && hi <= skv), || {
            format!("attention: a key range exceeds {skv} keys")
        })?;
        let mut words: Vec<u32> = r.iter().flat_map(|&(lo, hi)| [lo as u32, hi as u32]).collect();
        for chunk in r.chunks(block) {
            let lo = chunk.iter().map(|x| x.0).min().unwrap_or(0);
            let hi = chunk.iter().map(|x| x.1).max().unwrap_or(0);
            words.extend([lo as u32, hi as u32]);
        }
        let t = rec.engine().upload_u32(&format!("{} key ranges", q.name()), &words)?;
        bindings.push((5, rec.view(&t)?));
    }
    if let Some(m) = a.mask.key_mask {
        m.expect_dtype(DType::U32, "attention key mask")?;
        check(m.len() == skv, || format!("attention: key mask `{}` has {} values, expected {skv}", m.name(), m.len()))?;
        let mv = rec.view(m)?;
        check(mv.off == 0, || "attention: key mask must start its buffer".into())?;
        bindings.push((6, mv));
    }
    Ok(())
}

/// The checks every attention kernel makes of its arguments.
pub(super) fn check_args(a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    f32_only(&[(q, "q"), (k, "k"), (v, "v"), (o, "output")], "attention")?;
    let (sq, skv, d) = (q.rows(), k.rows(), a.head_dim);
    check(d > 0 && d <= MAX_HEAD_DIM && d % 4 == 0, || {
        format!("attention: head_dim {d} must be a multiple of 4 in 4..={MAX_HEAD_DIM}")
    })?;
    check(a.kv_heads > 0 && a.heads.is_multiple_of(a.kv_heads), || {
        format!("attention: {} query heads is not a multiple of {} KV heads", a.heads, a.kv_heads)
    })?;
    check(q.cols() == a.heads * d && o.cols() == a.heads * d && o.rows() == sq, || {
        format!(
            "attention: q `{}` {:?} / output `{}` {:?} must be ({sq}, {}·{d})",
            q.name(),
            q.shape(),
            o.name(),
            o.shape(),
            a.heads
        )
    })?;
    check(k.cols() == a.kv_heads * d && v.cols() == a.kv_heads * d && v.rows() == skv, || {
        format!(
            "attention: k `{}` {:?} / v `{}` {:?} must be (S_kv, {}·{d})",
            k.name(),
            k.shape(),
            v.name(),
            v.shape(),
            a.kv_heads
        )
    })?;
    check(skv > 0, || "attention: no keys".into())?;
    if let Some(p) = &a.prep {
        check(sq == skv && p.cos.rows() == sq, || {
            format!("attention: q/k preparation needs self-attention with one table row per position ({sq} × {skv})")
        })?;
        check(p.qk.rows() == sq && p.qk.cols() == (a.heads + a.kv_heads) * d, || {
            format!(
                "attention: q | k view `{}` {:?} must be ({sq}, ({} + {})·{d})",
                p.qk.name(),
                p.qk.shape(),
                a.heads,
                a.kv_heads
            )
        })?;
    }
    Ok(())
}

/// A split a caller names: 0 (none) or one of [`SPLITS`].
pub(super) fn check_split(split: u32) -> Result<()> {
    check(split == 0 || SPLITS.contains(&split), || {
        format!("attention: a key split of {split}; use 0 (none) or one of {SPLITS:?}")
    })
}
