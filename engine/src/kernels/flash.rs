//! Flash attention for hardware GPUs (`shaders/flash.wgsl`): the computation and masks of
//! [`attention`](super::attention), with q and K/V tiles staged in workgroup memory and the
//! q/k norm and rotary embedding ([`QkPrep`](super::attention::QkPrep)) fused into the staging.

use super::attention::{bind_masks, bucket, check_args, mask_variants, on_llvmpipe, Attention, LLVMPIPE_LOOP_LIMIT};
use super::norm::{FiniteFlag, Norm, NormKind};
use super::support::{check, params, u32_of};
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::KernelKey;
use crate::tensor::Tensor;
use crate::tuning::SPLITS;

/// Invocations per workgroup.
const WG: u32 = 64;

params! {
    "flash.wgsl",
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
        eps: f32,
        t_off: u32,
        t_stride: u32,
        nq_off: u32,
        nk_off: u32,
        x_off: u32,
        x_stride: u32,
        k_in: u32,
        w_off: u32,
        w_stride: u32,
        b_off: u32,
        scale_off: u32,
        shift_off: u32,
        mod_stride: u32,
        mod_group: u32,
        n_eps: f32,
        flag_slot: u32,
    }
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

/// (query rows, keys) per tile for a head_dim bucket: about 24 KiB of workgroup memory for q, K, V
/// and the probabilities, inside every adapter's 32 KiB (lavapipe, Metal) with room to spare.
fn tiles(db: u32) -> (u32, u32) {
    match db {
        64 => (16, 32),
        128 => (16, 16),
        _ => (8, 8),
    }
}

/// The q projection's part of a specialization: (weight dtype, modulated, flagged).
type QKey = Option<(u32, bool, bool)>;

/// Key splits the tuner may try (`SPLIT`): each one more dispatch (the combine pass).

/// The splits worth measuring for a shape: where its query blocks × heads leave a large GPU
/// (over 100 compute units) mostly idle, and each split would still walk at least two key tiles.
pub(super) fn split_candidates(sq: usize, skv: usize, heads: usize, head_dim: usize) -> Vec<u32> {
    let (bq, bk) = tiles(bucket(head_dim));
    let workgroups = sq.div_ceil(bq as usize) * heads;
    if workgroups >= 128 {
        return Vec::new();
    }
    SPLITS.into_iter().filter(|&s| skv >= 2 * s as usize * bk as usize).collect()
}

#[allow(clippy::too_many_arguments)]
fn key(
    db: u32,
    causal: bool,
    ranges: bool,
    key_mask: bool,
    norm: bool,
    rope: bool,
    qproj: QKey,
    split: u32,
) -> KernelKey {
    let (bq, bk) = tiles(db);
    let (wdt, modulate, flag) = qproj.unwrap_or((0, false, false));
    KernelKey::new(
        "flash.wgsl",
        &[
            ("COMBINE", 0),
            ("SPLIT", split),
            ("QPROJ", qproj.is_some() as u32),
            ("WDT", wdt),
            ("NMOD", modulate as u32),
            ("FLAG", flag as u32),
            ("W_BINDING", 12),
            ("DB", db),
            ("BQ", bq),
            ("BK", bk),
            ("WG", WG),
            ("CAUSAL", causal as u32),
            ("RANGES", ranges as u32),
            ("KEYMASK", key_mask as u32),
            ("QKNORM", norm as u32),
            ("ROPE", rope as u32),
        ],
    )
}

/// The combine pass of a split: the partials of `split` key runs into o.
fn combine_key(split: u32) -> KernelKey {
    KernelKey::new("flash.wgsl", &[("COMBINE", 1), ("SPLIT", split), ("WG", WG)])
}

pub(super) fn keys() -> Vec<KernelKey> {
    let mut v = Vec::new();
    // Every variant unsplit and split in 4 (the split count is only a loop constant).
    for split in [0, 4] {
        for (d, c, r, m) in mask_variants() {
            for (norm, rope) in [(false, false), (false, true), (true, true)] {
                v.push(key(d, c, r, m, norm, rope, None, split));
            }
            // Projected queries (cross-attention: no causal mask, no rotation).
            if !c {
                for wdt in 0..3 {
                    for (modulate, flag) in [(false, false), (false, true), (true, false), (true, true)] {
                        v.push(key(d, c, r, m, false, false, Some((wdt, modulate, flag)), split));
                    }
                }
            }
        }
    }
    v.extend(SPLITS.map(combine_key));
    v
}

/// Record attention on the flash kernel, whatever the engine's tuning (tests, benchmarks);
/// [`attention`](super::attention) picks it on hardware adapters.
pub fn attention_flash(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
) -> Result<()> {
    check_args(a, q, k, v, o)?;
    record(rec, a, q, k, v, o, 0)
}

/// [`attention_flash`] with the keys split `split` ways (2, 4 or 8; 0 for none): `split` workgroups per
/// (query block, head) each walk one run of the key tiles, and a combine pass merges their
/// partial softmax sums (tests, benchmarks; the tuner tries it where the grid is small).
pub fn attention_flash_split(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    split: u32,
) -> Result<()> {
    check_args(a, q, k, v, o)?;
    check_split(split)?;
    record(rec, a, q, k, v, o, split)
}

/// A split a caller names: 0 (none) or one of [`SPLITS`].
fn check_split(split: u32) -> Result<()> {
    check(split == 0 || SPLITS.contains(&split), || {
        format!("attention: a key split of {split}; use 0 (none) or one of {SPLITS:?}")
    })
}

/// Query rows up to which the flash kernel projects the queries itself.
pub const FUSED_Q_ROWS: usize = 64;

/// Whether the flash kernel can project these queries itself.
fn fusable(proj: &QProj) -> bool {
    proj.x.rows() <= FUSED_Q_ROWS
        && proj.norm.is_some_and(|n| n.kind == NormKind::Layer && n.weight.is_none() && n.bias.is_none())
}

/// Record attention whose queries are projected from `proj.x` (see [`QProj`]): inside the flash
/// kernel on hardware adapters where it can, else as a GEMM (its norm fused) into `proj.q`, then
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
    // Unsplit: every split's workgroups would project the queries again (the tuner measured the
    // split on attention alone, where it costs nothing of the kind).
    let flash = if fusable(proj) && a.prep.is_none() && a.mask.causal.is_none() {
        super::attention::use_flash(rec, a, proj.q, k)?.map(|_| 0)
    } else {
        None
    };
    let Some(split) = flash else {
        let norm = proj.norm.as_ref().map(|n| (n, proj.flag));
        super::Linear { bias: Some(proj.bias), norm, ..super::Linear::new(proj.x, proj.weight, proj.q) }.record(rec)?;
        return super::attention::attention(rec, a, proj.q, k, v, o);
    };
    record_with(rec, a, proj.q, k, v, o, Some(proj), split)
}

/// [`attention_projected`] on the flash kernel (keys split `split` ways, 0 for none), whatever
/// the engine's tuning (tests).
pub fn attention_projected_flash(
    rec: &mut Recorder,
    a: &Attention,
    proj: &QProj,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    split: u32,
) -> Result<()> {
    check_args(a, proj.q, k, v, o)?;
    check_split(split)?;
    record_with(rec, a, proj.q, k, v, o, Some(proj), split)
}

pub(super) fn record(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    split: u32,
) -> Result<()> {
    record_with(rec, a, q, k, v, o, None, split)
}

#[allow(clippy::too_many_arguments)]
fn record_with(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    proj: Option<&QProj>,
    split: u32,
) -> Result<()> {
    let (sq, skv, d) = (q.rows(), k.rows(), a.head_dim);
    let db = bucket(d);
    let (bq, bk) = tiles(db);
    if on_llvmpipe(rec) {
        // Loop iterations of one invocation over all tiles (staging, scores, P·V), against
        // llvmpipe's silent per-invocation limit.
        let keys = a.mask.ranges.map_or(skv, |r| r.iter().map(|x| x.1 - x.0).max().unwrap_or(0));
        let per_tile = (2 * bk * db + db * db) / WG + (bk / (WG / bq)) * (db / 4) + db / (WG / bq) * (bk + 1) + 8;
        let projection = proj.map_or(0, |p| 2 * p.x.cols() + (bq * db / WG) as usize * p.x.cols());
        let iterations = keys.div_ceil(bk as usize) * per_tile as usize + 2 * db as usize + projection;
        check(iterations < LLVMPIPE_LOOP_LIMIT, || {
            format!(
                "flash attention over {keys} keys with head_dim {d} needs about {iterations} loop iterations per \
                 invocation, beyond llvmpipe's limit of {LLVMPIPE_LOOP_LIMIT}"
            )
        })?;
    }
    let views = [rec.view(q)?, rec.view(k)?, rec.view(v)?, rec.view(o)?];
    let mut params = Params {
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
        eps: 0.0,
        t_off: 0,
        t_stride: 0,
        nq_off: 0,
        nk_off: 0,
        x_off: 0,
        x_stride: 0,
        k_in: 0,
        w_off: 0,
        w_stride: 0,
        b_off: 0,
        scale_off: 0,
        shift_off: 0,
        mod_stride: 0,
        mod_group: 1,
        n_eps: 0.0,
        flag_slot: 0,
    };
    let mut bindings: Vec<_> = views.into_iter().enumerate().map(|(i, v)| (i as u32 + 1, v)).collect();
    bind_masks(rec, a, q, sq, skv, bq as usize, &mut bindings)?;
    if let Some(p) = &a.prep {
        let (cv, sv) = (rec.view(p.cos)?, rec.view(p.sin)?);
        check(
            cv.off == sv.off && cv.stride == sv.stride && p.cos.cols() == d / 2 && p.sin.shape() == p.cos.shape(),
            || {
                format!(
                    "attention: rope tables `{}` / `{}` must be two ({sq}, {}) tensors of one layout",
                    p.cos.name(),
                    p.sin.name(),
                    d / 2
                )
            },
        )?;
        params.t_off = cv.off;
        params.t_stride = cv.stride;
        bindings.push((7, cv));
        bindings.push((8, sv));
        if let Some(n) = &p.norm {
            check(n.q.len() == d && n.k.len() == d && n.q_heads == a.heads, || {
                format!("attention: q/k norm weights must have {d} values and cover the {} q heads", a.heads)
            })?;
            let (qv, kv) = (rec.view(n.q)?, rec.view(n.k)?);
            params.eps = n.eps;
            params.nq_off = qv.off;
            params.nk_off = kv.off;
            bindings.push((9, qv));
            bindings.push((10, kv));
        }
    }
    let mut qkey = None;
    if let Some(pj) = proj {
        check(a.prep.is_none() && a.mask.causal.is_none(), || {
            "attention: projected queries take no rotation or causal mask".into()
        })?;
        check(fusable(pj), || {
            format!(
                "attention: the flash kernel projects at most {FUSED_Q_ROWS} query rows, normed by a LayerNorm \
                 without weights (AdaLN-modulated or not)"
            )
        })?;
        let n = pj.norm.as_ref().expect("fusable: a norm");
        let xv = rec.view(pj.x)?;
        pj.x.expect_dtype(crate::tensor::DType::F32, "attention q-projection input")?;
        pj.bias.expect_dtype(crate::tensor::DType::F32, "attention q-projection bias")?;
        check(pj.bias.len() == a.heads * d, || {
            format!("attention: q bias `{}` has {} values", pj.bias.name(), pj.bias.len())
        })?;
        check(pj.weight.row_stride().is_multiple_of(8) && pj.weight.offset().is_multiple_of(8), || {
            format!("attention: weight `{}` rows are not 8-aligned", pj.weight.name())
        })?;
        let (wv, bv) = (rec.view(pj.weight)?, rec.view(pj.bias)?);
        params.x_off = xv.off;
        params.x_stride = xv.stride;
        params.k_in = u32_of(pj.x.cols(), "q projection inputs")?;
        params.w_off = wv.off;
        params.w_stride = wv.stride;
        params.b_off = bv.off;
        params.n_eps = n.eps;
        // The kernel reads the input rows, not q: binding q would not match its layout.
        bindings.retain(|(slot, _)| *slot != 1);
        bindings.push((11, xv));
        bindings.push((12, wv));
        bindings.push((13, bv));
        let mut nb = Vec::new();
        let bound = super::norm::bind(rec, n, pj.flag, sq, pj.x.cols(), [0, 0, 14, 15], &mut nb)?;
        bindings.extend(nb);
        params.scale_off = bound.scale_off;
        params.shift_off = bound.shift_off;
        params.mod_stride = bound.mod_stride;
        params.mod_group = bound.mod_group;
        params.flag_slot = bound.flag_slot;
        qkey = Some((pj.weight.dtype().wdt()?, n.modulation.is_some(), pj.flag.is_some()));
    }
    let prep = a.prep.as_ref();
    let key = key(
        db,
        a.mask.causal.is_some(),
        a.mask.ranges.is_some(),
        a.mask.key_mask.is_some(),
        prep.is_some_and(|p| p.norm.is_some()),
        prep.is_some(),
        qkey,
        split,
    );
    let label = format!("flash attention {}", q.name());
    let grid = [params.sq.div_ceil(bq), params.heads, split.max(1)];
    if split == 0 {
        return rec.dispatch(key, &label, &params, bindings, grid);
    }
    // Split: the partials into scratch (the combine, the very next dispatch, reads them), o
    // written by the combine.
    let part = rec.scratch(&[split as usize * sq * a.heads, d + 2])?;
    let pv = rec.view(&part)?;
    check(pv.off == 0, || "attention: split partials must start their buffer".into())?;
    let o_view = bindings.iter().find(|(slot, _)| *slot == 4).map(|(_, v)| v.clone()).expect("o is bound");
    bindings.retain(|(slot, _)| *slot != 4);
    bindings.push((16, pv.clone()));
    rec.dispatch(key, &label, &params, bindings, grid)?;
    let total = u32_of(sq * a.heads * d, "attention outputs")?;
    rec.dispatch(
        combine_key(split),
        &format!("flash combine {}", q.name()),
        &params,
        vec![(4, o_view), (16, pv)],
        [total.div_ceil(WG), 1, 1],
    )
}
