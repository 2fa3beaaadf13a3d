// Row normalization, one workgroup per row:
//   RMS == 0: LayerNorm   y = (x - mean) / sqrt(var + eps) [· w] [+ b]
//   RMS == 1: RMSNorm     y = x / sqrt(mean(x²) + eps) [· w]        (per row, or per head by viewing
//                                                                  (S, H·D) as (S·H, D))
//   MODULATE: AdaLN       y = norm(x) · (1 + scale) + shift, scale/shift rows from `md`
// Statistics are two-pass in f32 (mean first, then centred squares) for accuracy on large means.
//   FLAG:     flags[flag_slot] = bits of 1.0 when the row's sum of squares is not finite, i.e. the
//             row holds a NaN or an infinity, or is so large its statistics overflow. The flags
//             are atomics here and f32 (0.0 or 1.0) to the host, which zeroes them before a run.
// Defines: WG, RMS, AFFINE, BIAS, MODULATE, FLAG, SUBGROUPS.

#include "reduce.wgsl"

#params

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
#if AFFINE
@group(0) @binding(3) var<storage, read> nw: array<f32>;
#endif
#if BIAS
@group(0) @binding(4) var<storage, read> nb: array<f32>;
#endif
#if MODULATE
@group(0) @binding(5) var<storage, read> md: array<f32>;
#endif
#if FLAG
@group(0) @binding(6) var<storage, read_write> flags: array<atomic<u32>>;
#endif

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32
#if SUBGROUPS
    , @builtin(subgroup_id) sg_id: u32, @builtin(num_subgroups) sg_count: u32,
    @builtin(subgroup_invocation_id) sg_lane: u32
#endif
) {
#if SUBGROUPS
    let lane = Lane(lid, sg_id, sg_count, sg_lane);
#else
    let lane = Lane(lid);
#endif
    let row = wid.x + wid.y * 65535u;
    if (row >= p.rows) {
        return;
    }
    let xb = p.x_off + row * p.x_stride;
    let n = f32(p.cols);
#if RMS == 0
    var s = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        s += x[xb + c];
    }
    let mean = wg_sum(s, lane) / n;
#else
    let mean = 0.0;
#endif
    var q = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        let d = x[xb + c] - mean;
        q += d * d;
    }
    let squares = wg_sum(q, lane);
#if FLAG
    // By the bits: an all-ones exponent is an infinity or a NaN (compilers may assume neither
    // exists in float comparisons).
    if (lid == 0u && (bitcast<u32>(squares) & 0x7f800000u) == 0x7f800000u) {
        atomicOr(&flags[p.flag_slot], 0x3f800000u);
    }
#endif
    let inv = inverseSqrt(squares / n + p.eps);
    let yb = p.y_off + row * p.y_stride;
#if MODULATE
    let mrow = select(0u, (row / max(p.mod_group, 1u)) * p.mod_stride, p.mod_stride != 0u);
#endif
    for (var c = lid; c < p.cols; c += WG) {
        var v = (x[xb + c] - mean) * inv;
#if AFFINE
        v *= nw[p.w_off + c];
#endif
#if BIAS
        v += nb[p.b_off + c];
#endif
#if MODULATE
        v = v * (1.0 + md[p.scale_off + mrow + c]) + md[p.shift_off + mrow + c];
#endif
        y[yb + c] = v;
    }
}
