//! Multi-head attention (self, causal, segmented, cross, grouped-query) with an online softmax.

use super::{check, f32_only, u32_of};
use crate::engine::Tuning;
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::KernelKey;
use crate::tensor::{DType, Tensor};

/// The largest head_dim the kernel accepts (the World Adapter's 2048 / 8 heads).
pub const MAX_HEAD_DIM: usize = 256;

/// Which keys each query row may see.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mask<'a> {
    /// Query row i sees keys up to i + causal_shift (inclusive).
    pub causal: Option<usize>,
    /// u32 pairs [lo, hi) per query row: segments (one image per segment).
    pub ranges: Option<&'a Tensor>,
    /// u32 per key, 0 = padding: key-padding mask.
    pub key_mask: Option<&'a Tensor>,
}

#[derive(Clone, Copy, Debug)]
pub struct Attention<'a> {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// Usually 1/√head_dim.
    pub scale: f32,
    pub mask: Mask<'a>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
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
    pad: u32,
}

fn key(t: &Tuning, causal: bool, ranges: bool, key_mask: bool) -> KernelKey {
    let wg = t.reduce_wg;
    KernelKey::new(
        "attention.wgsl",
        &[
            ("WG", wg),
            ("MAX_D", (MAX_HEAD_DIM as u32).div_ceil(wg) * wg),
            ("CAUSAL", causal as u32),
            ("RANGES", ranges as u32),
            ("KEYMASK", key_mask as u32),
        ],
    )
}

pub(super) fn keys(t: &Tuning) -> Vec<KernelKey> {
    let mut v = Vec::new();
    for c in [false, true] {
        for r in [false, true] {
            for m in [false, true] {
                v.push(key(t, c, r, m));
            }
        }
    }
    v
}

/// Record `o = softmax(q·kᵀ·scale + mask)·v` per head. q: (Sq, heads·D), k and v: (Skv, kv_heads·D),
/// o: (Sq, heads·D); any may be column views of fused projections.
pub fn attention(rec: &mut Recorder, a: &Attention, q: &Tensor, k: &Tensor, v: &Tensor, o: &Tensor) -> Result<()> {
    f32_only(&[(q, "q"), (k, "k"), (v, "v"), (o, "output")], "attention")?;
    let (sq, skv, d) = (q.rows(), k.rows(), a.head_dim);
    check(d > 0 && d <= MAX_HEAD_DIM, || format!("attention: head_dim {d} not in 1..={MAX_HEAD_DIM}"))?;
    check(a.kv_heads > 0 && a.heads % a.kv_heads == 0, || {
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
        pad: 0,
    };
    let mut bindings: Vec<_> = views.into_iter().enumerate().map(|(i, v)| (i as u32 + 1, v)).collect();
    if let Some(r) = a.mask.ranges {
        r.expect_dtype(DType::U32, "attention ranges")?;
        check(r.len() == 2 * sq, || {
            format!("attention: ranges `{}` has {} values, expected 2·{sq}", r.name(), r.len())
        })?;
        let rv = rec.view(r)?;
        check(rv.off == 0, || "attention: ranges must start their buffer".into())?;
        bindings.push((5, rv));
    }
    if let Some(m) = a.mask.key_mask {
        m.expect_dtype(DType::U32, "attention key mask")?;
        check(m.len() == skv, || format!("attention: key mask `{}` has {} values, expected {skv}", m.name(), m.len()))?;
        let mv = rec.view(m)?;
        check(mv.off == 0, || "attention: key mask must start its buffer".into())?;
        bindings.push((6, mv));
    }
    let t = rec.engine().tuning;
    let key = key(&t, a.mask.causal.is_some(), a.mask.ranges.is_some(), a.mask.key_mask.is_some());
    let label = format!("attention {}", q.name());
    rec.dispatch(key, &label, &params, bindings, [params.sq, params.heads, 1])
}
