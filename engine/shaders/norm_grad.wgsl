// The backward pass of a LayerNorm, one workgroup per row: from the row's input x and the gradient
// dy of y = n·(1 + scale)·w + shift, n = (x − mean)/√(var + eps), the gradient of x:
//   g  = dy·(1 + scale)·w
//   dx = (g − mean(g) − n·mean(g·n)) / √(var + eps)
// (the shift and a bias do not reach x). Statistics two-pass in f32, as the forward norm.
//   MODULATE: scale from `md` (the AdaLN modulation row of the forward, same offsets and groups)
//   AFFINE:   the weight w
//   ACCUMULATE: dx += the result (the residual stream's gradient collects every branch's)
// Defines: WG, AFFINE, MODULATE, ACCUMULATE, SUBGROUPS.

#include "reduce.wgsl"

#params

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
#if AFFINE
@group(0) @binding(4) var<storage, read> nw: array<f32>;
#endif
#if MODULATE
@group(0) @binding(5) var<storage, read> md: array<f32>;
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
    let gb = p.dy_off + row * p.dy_stride;
    let n = f32(p.cols);
    var s = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        s += x[xb + c];
    }
    let mean = wg_sum(s, lane) / n;
    var q = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        let d = x[xb + c] - mean;
        q += d * d;
    }
    let inv = inverseSqrt(wg_sum(q, lane) / n + p.eps);
    // The modulation row of this row (unused without MODULATE).
    let mrow = select(0u, (row / max(p.mod_group, 1u)) * p.mod_stride, p.mod_stride != 0u);
    var sg = 0.0;
    var sgn = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        let g = grad_in(gb, c, mrow);
        sg += g;
        sgn += g * (x[xb + c] - mean) * inv;
    }
    let g_mean = wg_sum(sg, lane) / n;
    let gn_mean = wg_sum(sgn, lane) / n;
    let ob = p.dx_off + row * p.dx_stride;
    for (var c = lid; c < p.cols; c += WG) {
        let g = grad_in(gb, c, mrow);
        let v = inv * (g - g_mean - (x[xb + c] - mean) * inv * gn_mean);
#if ACCUMULATE
        dx[ob + c] = dx[ob + c] + v;
#else
        dx[ob + c] = v;
#endif
    }
}

// dy·(1 + scale)·w at column c of the row whose dy starts at gb (modulation row at mrow).
fn grad_in(gb: u32, c: u32, mrow: u32) -> f32 {
    var g = dy[gb + c];
#if MODULATE
    g *= 1.0 + md[p.scale_off + mrow + c];
#endif
#if AFFINE
    g *= nw[p.w_off + c];
#endif
    return g;
}
