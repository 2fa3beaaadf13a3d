//! The backward pass of attention (`shaders/attention_grad.wgsl`): dq from one pass over each
//! query row's keys, dk and dv from one over each key's queries, the softmax recomputed from q
//! and k. For the action expert's vector-Jacobian product, whose sequences are short (tens of
//! rows): one invocation per row, like the row kernel.

use super::spec::{bind_masks, bucket, check_args, on_llvmpipe, Attention, LLVMPIPE_LOOP_LIMIT};
use crate::error::Result;
use crate::graph::Recorder;
use crate::kernels::support::{check, f32_only, params, u32_of};
use crate::shader::{Kernel, KernelKey};
use crate::tensor::Tensor;
use crate::tuning::{Caps, Tuning};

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
        do_off: u32,
        do_stride: u32,
        /// dq (pass 0) or dk (pass 1).
        g_off: u32,
        g_stride: u32,
        /// dv (pass 1).
        v2_off: u32,
        v2_stride: u32,
        causal_shift: u32,
        scale: f32,
        pad0: u32,
    }
}

/// The attention backward kernel.
pub(crate) const KERNEL: Kernel =
    Kernel { file: "attention_grad.wgsl", params: Params::LAYOUT, inline_params: false, specializations: keys };

const WG: u32 = 64;

fn key(pass: u32, max_d: u32, causal: bool, ranges: bool, key_mask: bool) -> KernelKey {
    KernelKey::new(
        &KERNEL,
        &[
            ("WG", WG),
            ("MAX_D", max_d),
            ("PASS", pass),
            ("CAUSAL", causal as u32),
            ("RANGES", ranges as u32),
            ("KEYMASK", key_mask as u32),
        ],
    )
}

fn keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    super::spec::mask_variants().flat_map(|(d, c, r, m)| [key(0, d, c, r, m), key(1, d, c, r, m)]).collect()
}

/// Where the gradients of an attention's inputs go: `dq` always; `dk` and `dv` when the keys and
/// values depend on what is differentiated (self-attention), `None` when they are constants (the
/// DiT's cross-attention to the world tokens).
pub struct AttentionGrads<'a> {
    pub dq: &'a Tensor,
    pub dkv: Option<(&'a Tensor, &'a Tensor)>,
}

/// The gradients of `o = attention(q, k, v)` (as [`super::attention`] records it, the same masks)
/// from `dout`, o's gradient: written, not accumulated. `stats` is (sq, 3·heads) scratch.
#[allow(clippy::too_many_arguments)]
pub fn attention_grad(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    dout: &Tensor,
    stats: &Tensor,
    grads: AttentionGrads,
) -> Result<()> {
    check_args(a, q, k, v, dout)?;
    check(a.prep.is_none(), || "attention grad: q/k preparation (RoPE, head norms) has no backward pass".into())?;
    f32_only(&[(stats, "stats"), (grads.dq, "dq")], "attention grad")?;
    let (sq, skv, d) = (q.rows(), k.rows(), a.head_dim);
    check(grads.dq.rows() == sq && grads.dq.cols() == q.cols(), || {
        format!("attention grad: dq `{}` {:?} must be shaped as q {:?}", grads.dq.name(), grads.dq.shape(), q.shape())
    })?;
    check(stats.len() >= sq * 3 * a.heads && stats.is_contiguous(), || {
        format!("attention grad: stats `{}` needs {} contiguous values", stats.name(), sq * 3 * a.heads)
    })?;
    if let Some((dk, dv)) = grads.dkv {
        f32_only(&[(dk, "dk"), (dv, "dv")], "attention grad")?;
        check(dk.rows() == skv && dk.cols() == k.cols() && dv.rows() == skv && dv.cols() == v.cols(), || {
            format!("attention grad: dk `{}` / dv `{}` must be shaped as k {:?}", dk.name(), dv.name(), k.shape())
        })?;
    }
    if on_llvmpipe(rec) {
        // Each invocation's loop iterations (llvmpipe stops every loop past its limit, silently).
        let keys_per_row = a.mask.ranges.map_or(skv, |r| r.iter().map(|x| x.1 - x.0).max().unwrap_or(0));
        let d4 = d / 4;
        let queries = keys_per_row * (4 * d4 + 3) + 3 * d4;
        let keys = (a.heads / a.kv_heads) * sq * (4 * d4 + 2) + 4 * d4;
        let worst = if grads.dkv.is_some() { queries.max(keys) } else { queries };
        check(worst < LLVMPIPE_LOOP_LIMIT, || {
            format!(
                "attention grad over {sq} × {keys_per_row} rows with head_dim {d} needs {worst} loop iterations per \
                 invocation, beyond llvmpipe's limit of {LLVMPIPE_LOOP_LIMIT}"
            )
        })?;
    }
    let (qv, kv, vv, gv) = (rec.view(q)?, rec.view(k)?, rec.view(v)?, rec.view(dout)?);
    let base = Params {
        sq: u32_of(sq, "query rows")?,
        skv: u32_of(skv, "key rows")?,
        heads: u32_of(a.heads, "heads")?,
        kv_heads: u32_of(a.kv_heads, "kv heads")?,
        d: d as u32,
        q_off: qv.off,
        q_stride: qv.stride,
        k_off: kv.off,
        k_stride: kv.stride,
        v_off: vv.off,
        v_stride: vv.stride,
        do_off: gv.off,
        do_stride: gv.stride,
        g_off: 0,
        g_stride: 0,
        v2_off: 0,
        v2_stride: 0,
        causal_shift: u32_of(a.mask.causal.unwrap_or(0), "causal shift")?,
        scale: a.scale,
        pad0: 0,
    };
    let inputs = vec![(1, qv), (2, kv), (3, vv), (4, gv)];
    let masks = (a.mask.causal.is_some(), a.mask.ranges.is_some(), a.mask.key_mask.is_some());
    // One invocation per row: the ranges' per-block unions are not read.
    let mut mask_bindings = Vec::new();
    bind_masks(rec, a, q, sq, skv, 1, &mut mask_bindings)?;
    let sv = rec.view(stats)?;

    let dqv = rec.view(grads.dq)?;
    let params = Params { g_off: dqv.off, g_stride: dqv.stride, ..base };
    let mut bindings = inputs.clone();
    bindings.extend(mask_bindings.iter().cloned());
    bindings.extend([(7, sv.clone()), (8, dqv)]);
    let label = format!("attention grad dq {}", grads.dq.name());
    rec.dispatch(
        key(0, bucket(d), masks.0, masks.1, masks.2),
        &label,
        &params,
        bindings,
        [base.sq.div_ceil(WG), base.heads, 1],
    )?;

    if let Some((dk, dv)) = grads.dkv {
        let (dkv, dvv) = (rec.view(dk)?, rec.view(dv)?);
        let params = Params { g_off: dkv.off, g_stride: dkv.stride, v2_off: dvv.off, v2_stride: dvv.stride, ..base };
        let mut bindings = inputs;
        bindings.extend(mask_bindings);
        bindings.extend([(7, sv), (8, dkv), (9, dvv)]);
        let label = format!("attention grad dk dv {}", dk.name());
        let grid = [base.skv.div_ceil(WG), base.kv_heads, 1];
        rec.dispatch(key(1, bucket(d), masks.0, masks.1, masks.2), &label, &params, bindings, grid)?;
    }
    Ok(())
}
