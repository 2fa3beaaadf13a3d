//! Multi-head attention (self, causal, segmented, cross, grouped-query) with an online softmax.

use super::support::{check, f32_only, params, u32_of};
use crate::choices::Choice;
use crate::engine::Engine;
use crate::error::Result;
use crate::graph::Recorder;
use crate::rng::SplitMix64;
use crate::shader::KernelKey;
use crate::tensor::{DType, Tensor};
use crate::tuning::{AttentionKernel, AttentionShape};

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
}

/// The per-head norm and rotary embedding of q and k before the scores (the text model's q_norm,
/// k_norm and MRoPE; the vision tower's 2-D RoPE), for self-attention (query row i and key row i
/// are the same position, row i of the tables). The flash kernel applies them as it stages q and
/// k; otherwise they are recorded first, in place, as one [`super::rope_normed`] (or
/// [`super::rope`]) dispatch over `qk`, the adjacent q | k columns the q and k views lie in.
#[derive(Clone, Copy, Debug)]
pub struct QkPrep<'a> {
    pub qk: &'a Tensor,
    /// (rows, head_dim / 2) angle tables.
    pub cos: &'a Tensor,
    pub sin: &'a Tensor,
    /// Per-head RMSNorm weights (q heads, then k heads), when there is one.
    pub norm: Option<super::rope::HeadNorm<'a>>,
}

params! {
    "attention.wgsl",
    struct Params {
        sq: u32,
        skv: u32,
        heads: u32,
        kv_heads: u32,
        d: u32,
        q_off: u32,
        q_stride: u32,
        k_off: u32,
        k_stride: u32,
        v_off: u32,
        v_stride: u32,
        o_off: u32,
        o_stride: u32,
        causal_shift: u32,
        scale: f32,
        pad0: u32,
    }
}

/// Query rows per workgroup (one invocation each).
const WG: u32 = 64;
/// Loop iterations llvmpipe allows one invocation (Mesa's `LP_MAX_TGSI_LOOP_ITERATIONS`).
pub const LLVMPIPE_LOOP_LIMIT: usize = 65535;

/// Whether the engine runs on llvmpipe (whose loop limit the launchers respect).
pub(super) fn on_llvmpipe(rec: &Recorder) -> bool {
    let info = &rec.engine().gpu.info;
    info.device_type == wgpu::DeviceType::Cpu && info.driver.contains("llvmpipe")
}
/// Keys per tile: the running maximum (and the accumulator rescale) is updated once per tile.
const BK: u32 = 16;
/// head_dim buckets: private arrays are sized by the bucket, not by the largest head_dim.
pub(super) const D_BUCKETS: [u32; 3] = [64, 128, 256];

pub(super) fn bucket(head_dim: usize) -> u32 {
    D_BUCKETS.into_iter().find(|&b| head_dim as u32 <= b).unwrap_or(MAX_HEAD_DIM as u32)
}

fn key(max_d: u32, causal: bool, ranges: bool, key_mask: bool) -> KernelKey {
    KernelKey::new(
        "attention.wgsl",
        &[
            ("WG", WG),
            ("MAX_D", max_d),
            ("BK", BK),
            ("CAUSAL", causal as u32),
            ("RANGES", ranges as u32),
            ("KEYMASK", key_mask as u32),
        ],
    )
}

/// Every (head_dim bucket, causal, key ranges, key mask) an attention kernel is specialized for.
pub(super) fn mask_variants() -> impl Iterator<Item = (u32, bool, bool, bool)> {
    let flags = [false, true];
    D_BUCKETS.into_iter().flat_map(move |d| {
        flags.into_iter().flat_map(move |c| flags.into_iter().flat_map(move |r| flags.map(move |m| (d, c, r, m))))
    })
}

pub(super) fn keys() -> Vec<KernelKey> {
    mask_variants().map(|(d, c, r, m)| key(d, c, r, m)).collect()
}

/// Record `o = softmax(q·kᵀ·scale + mask)·v` per head. q: (Sq, heads·D), k and v: (Skv, kv_heads·D),
/// o: (Sq, heads·D); any may be column views of fused projections. The engine's tuning picks the
/// kernel: the flash kernel on hardware adapters, attention.wgsl on software ones.
pub fn attention(rec: &mut Recorder, a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    check_args(a, q, k, v, o)?;
    if let Some(split) = use_flash(rec, a, q, k)? {
        return super::flash::record(rec, a, q, k, v, o, split);
    }
    record_rows(rec, a, q, k, v, o)
}

/// Whether the engine records this attention on the flash kernel, and with which key split (0:
/// none): the tuner's choice for its shape, else the fixed table's (`Tuning::flash`, unsplit).
pub(super) fn use_flash(rec: &Recorder, a: &Attention, q: &Tensor, k: &Tensor) -> Result<Option<u32>> {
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
    Ok(match crate::tuner::choose(engine, shape, fixed, |_| true, || measure(engine, shape, fixed))? {
        AttentionKernel::Flash { split } => Some(split),
        AttentionKernel::Rows => None,
    })
}

/// Record an attention on `kernel`, untuned: what the tuner times.
pub(crate) fn record_attention_on(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    kernel: AttentionKernel,
) -> Result<()> {
    check_args(a, q, k, v, o)?;
    match kernel {
        AttentionKernel::Flash { split } => super::flash::record(rec, a, q, k, v, o, split),
        AttentionKernel::Rows => record_rows(rec, a, q, k, v, o),
    }
}

/// Every attention kernel (and key split worth trying) timed at `s` on random inputs and checked
/// against the row kernel to 1e-4 of the largest output.
fn measure(engine: &Engine, s: AttentionShape, fixed: AttentionKernel) -> Result<Choice<AttentionKernel>> {
    let mut kernels = vec![AttentionKernel::Rows, AttentionKernel::Flash { split: 0 }];
    kernels.extend(
        super::flash::split_candidates(s.sq, s.skv, s.heads, s.head_dim)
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
    };
    let record =
        |rec: &mut Recorder, kernel: AttentionKernel, o: &Tensor| record_attention_on(rec, &a, &q, &k, &v, o, kernel);
    crate::tuner::pick(engine, &candidates, fixed, &record, &[s.sq, s.heads * d])
}

/// attention.wgsl, after the q/k prep as its own dispatch.
fn record_rows(rec: &mut Recorder, a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    if let Some(prep) = &a.prep {
        let heads = a.heads + a.kv_heads;
        match &prep.norm {
            Some(n) => super::rope::rope_normed(rec, prep.qk, heads, a.head_dim, n, prep.cos, prep.sin)?,
            None => super::rope::rope(rec, prep.qk, heads, a.head_dim, prep.cos, prep.sin)?,
        }
    }
    record(rec, a, q, k, v, o)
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

fn record(rec: &mut Recorder, a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    check_args(a, q, k, v, o)?;
    let (sq, skv, d) = (q.rows(), k.rows(), a.head_dim);
    // llvmpipe (Mesa's software rasterizer) ends every loop of an invocation once the invocation
    // has run 65535 loop iterations in total, silently; refuse shapes that would get there rather
    // than return wrong numbers.
    let engine = rec.engine();
    if engine.gpu.info.device_type == wgpu::DeviceType::Cpu && engine.gpu.info.driver.contains("llvmpipe") {
        let keys_per_row = a.mask.ranges.map_or(skv, |r| r.iter().map(|x| x.1 - x.0).max().unwrap_or(0));
        let iterations = keys_per_row * (d / 2 + 2) + d;
        check(iterations < LLVMPIPE_LOOP_LIMIT, || {
            format!(
                "attention over {keys_per_row} keys with head_dim {d} needs {iterations} loop iterations per \
                 invocation, beyond llvmpipe's limit of {LLVMPIPE_LOOP_LIMIT}; use fewer keys per row on this \
                 software adapter (a hardware adapter has no such limit)"
            )
        })?;
    }
    let views = [rec.view(q)?, rec.view(k)?, rec.view(v)?, rec.view(o)?];
    let params = Params {
        sq: u32_of(sq, "query rows")?,
        skv: u32_of(skv, "key rows")?,
        heads: u32_of(a.heads, "heads")?,
        kv_heads: u32_of(a.kv_heads, "kv heads")?,
        d: d as u32,
        q_off: views[0].off,
        q_stride: views[0].stride,
        k_off: views[1].off,
        k_stride: views[1].stride,
        v_off: views[2].off,
        v_stride: views[2].stride,
        o_off: views[3].off,
        o_stride: views[3].stride,
        causal_shift: u32_of(a.mask.causal.unwrap_or(0), "causal shift")?,
        scale: a.scale,
        pad0: 0,
    };
    let mut bindings: Vec<_> = views.into_iter().enumerate().map(|(i, v)| (i as u32 + 1, v)).collect();
    bind_masks(rec, a, q, sq, skv, WG as usize, &mut bindings)?;
    let key = key(bucket(d), a.mask.causal.is_some(), a.mask.ranges.is_some(), a.mask.key_mask.is_some());
    let label = format!("attention {}", q.name());
    rec.dispatch(key, &label, &params, bindings, [params.sq.div_ceil(WG), params.heads, 1])
}
