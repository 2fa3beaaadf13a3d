//! The row attention kernel (`shaders/attention.wgsl`): one query row per invocation with an
//! online softmax over tiles of keys, which suits software rasterizers.

use super::spec::{bind_masks, bucket, check_args, mask_variants, Attention, LLVMPIPE_LOOP_LIMIT};
use crate::error::Result;
use crate::graph::Recorder;
use crate::kernels::support::{check, params, u32_of};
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
        o_off: u32,
        o_stride: u32,
        causal_shift: u32,
        scale: f32,
        pad0: u32,
    }
}

/// The row attention kernel.
pub(crate) const KERNEL: Kernel =
    Kernel { file: "attention.wgsl", params: Params::LAYOUT, inline_params: true, specializations: keys };

/// Query rows per workgroup (one invocation each).
const WG: u32 = 64;
/// Keys per tile: the running maximum (and the accumulator rescale) is updated once per tile.
const BK: u32 = 16;
fn key(max_d: u32, causal: bool, ranges: bool, key_mask: bool) -> KernelKey {
    KernelKey::new(
        &KERNEL,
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

pub(crate) fn keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    mask_variants().map(|(d, c, r, m)| key(d, c, r, m)).collect()
}

/// attention.wgsl, after the q/k prep as its own dispatch.
pub(super) fn record_rows(
    rec: &mut Recorder,
    a: &Attention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
) -> Result<()> {
    if let Some(prep) = &a.prep {
        let heads = a.heads + a.kv_heads;
        match &prep.norm {
            Some(n) => crate::kernels::rope::rope_normed(rec, prep.qk, heads, a.head_dim, n, prep.cos, prep.sin)?,
            None => crate::kernels::rope::rope(rec, prep.qk, heads, a.head_dim, prep.cos, prep.sin)?,
        }
    }
    record(rec, a, q, k, v, o)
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
