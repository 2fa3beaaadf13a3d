//! Flash attention for hardware GPUs (`shaders/flash.wgsl`): the computation and masks of the row
//! kernel, with q and K/V tiles staged in workgroup memory and the q/k norm and rotary embedding
//! ([`QkPrep`](super::QkPrep)) fused into the staging; with few query rows under a weightless
//! LayerNorm, the q projection too ([`QProj`]); optionally the keys split in runs and a combine
//! pass (split-KV).

use super::spec::{bind_masks, bucket, mask_variants, on_llvmpipe, Attention, QProj, LLVMPIPE_LOOP_LIMIT};
use crate::error::Result;
use crate::graph::Recorder;
use crate::kernels::norm::NormKind;
use crate::kernels::support::{check, params, u32_of};
use crate::shader::{Kernel, KernelKey};
use crate::tensor::Tensor;
use crate::tuning::{Caps, Tuning, SPLITS};

/// Invocations per workgroup.
const WG: u32 = 64;

params! {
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
        /// QPROJ: the input rows, W_q and b_q, the norm's modulation and flag.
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

/// The flash attention kernel (and its split-KV combine pass).
pub(crate) const KERNEL: Kernel = Kernel {
    file: "flash.wgsl",
    params: Params::LAYOUT,
    // Not inlined: llvmpipe, the one adapter that inlines, never takes this kernel from its fixed
    // table, and a pipeline per test shape made a cold CI run minutes longer.
    inline_params: false,
    specializations: keys,
};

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

/// The key splits (`SPLIT`; each costs one more dispatch, the combine pass) worth measuring for
/// a shape: where its query blocks × heads leave a large GPU (over 100 compute units) mostly
/// idle, and each split would still walk at least two key tiles.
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
        &KERNEL,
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
    KernelKey::new(&KERNEL, &[("COMBINE", 1), ("SPLIT", split), ("WG", WG)])
}

pub(crate) fn keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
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

/// Query rows up to which the flash kernel projects the queries itself.
pub const FUSED_Q_ROWS: usize = 64;

/// Whether the flash kernel can project these queries itself.
pub(super) fn fusable(proj: &QProj) -> bool {
    // A quantized projection goes through the GEMM, the one kernel that reads scales.
    proj.x.rows() <= FUSED_Q_ROWS
        && !proj.weight.dtype().is_quantized()
        && proj.norm.is_some_and(|n| n.kind == NormKind::Layer && n.weight.is_none() && n.bias.is_none())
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

/// The flash kernel with the queries projected inside it (after `attention_projected`'s checks).
pub(super) fn record_projected(
    rec: &mut Recorder,
    a: &Attention,
    proj: &QProj,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    split: u32,
) -> Result<()> {
    record_with(rec, a, proj.q, k, v, o, Some(proj), split)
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
        let bound = crate::kernels::norm::bind(rec, n, pj.flag, sq, pj.x.cols(), [0, 0, 14, 15], &mut nb)?;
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
