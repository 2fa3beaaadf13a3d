// The backward pass of attention.wgsl's o = softmax(q·kᵀ·scale + mask)·v, per head, from the
// gradient `dout` of o, recomputing the softmax from q and k (nothing of the forward is kept):
//   p_ij = softmax_j(s_ij), dp_ij = dout_i·v_j, delta_i = Σ_j p_ij·dp_ij, ds_ij = p_ij·(dp_ij − delta_i)
//   dq_i = scale·Σ_j ds_ij·k_j      dk_j = scale·Σ_i ds_ij·q_i      dv_j = Σ_i p_ij·dout_i
// PASS 0: one invocation per (query row, head): three walks over the row's keys (the softmax's
//         maximum and sum, then delta, then dq); writes dq and the row's (max, sum, delta) to
//         `stats` for PASS 1.
// PASS 1: one invocation per (key row, KV head): walks every query row that sees the key (in every
//         query head sharing the KV head), with the stats of PASS 0; writes dk and dv. A
//         cross-attention whose keys and values are constants skips it.
// Masks as the forward (attention_mask.wgsl); a query row with no visible key contributes nothing.
// Defines: WG, MAX_D (>= head_dim, multiple of 4), PASS, CAUSAL, RANGES, KEYMASK.

#params

@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> dout: array<f32>;
#include "attention_mask.wgsl"
#if PASS == 0
@group(0) @binding(7) var<storage, read_write> stats: array<f32>;
@group(0) @binding(8) var<storage, read_write> dq: array<f32>;
#else
@group(0) @binding(7) var<storage, read> stats: array<f32>;
@group(0) @binding(8) var<storage, read_write> dk: array<f32>;
@group(0) @binding(9) var<storage, read_write> dv: array<f32>;
#endif

const NEG: f32 = -3.0e38;
const D4: u32 = MAX_D / 4u;

// The identity clamp of attention.wgsl: keeps llvmpipe from unrolling every loop by array size.
fn dim(c: u32) -> u32 {
    return min(c, D4 - 1u);
}

fn ld4(buf: u32, i: u32) -> vec4<f32> {
    switch buf {
        case 0u: { return vec4<f32>(q[i], q[i + 1u], q[i + 2u], q[i + 3u]); }
        case 1u: { return vec4<f32>(k[i], k[i + 1u], k[i + 2u], k[i + 3u]); }
        case 2u: { return vec4<f32>(v[i], v[i + 1u], v[i + 2u], v[i + 3u]); }
        default: { return vec4<f32>(dout[i], dout[i + 1u], dout[i + 2u], dout[i + 3u]); }
    }
}

fn sum4(a: vec4<f32>) -> f32 {
    return a.x + a.y + a.z + a.w;
}

#if PASS == 0
@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x * WG + lid;
    if (row >= p.sq) {
        return;
    }
    let h = wid.y;
    let kvh = h / (p.heads / p.kv_heads);
    let d4 = p.d / 4u;
    let span = key_span(row, 0u, row, 1u);
    let lo = span.x;
    let hi = span.y;
    var qr: array<vec4<f32>, D4>;
    var gr: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    let qb = p.q_off + row * p.q_stride + h * p.d;
    let gb = p.do_off + row * p.do_stride + h * p.d;
    for (var c = 0u; c < d4; c++) {
        qr[dim(c)] = ld4(0u, qb + 4u * c) * p.scale;
        gr[dim(c)] = ld4(3u, gb + 4u * c);
        acc[dim(c)] = vec4<f32>(0.0);
    }
    let kb = p.k_off + kvh * p.d;
    let vb = p.v_off + kvh * p.d;
    // The softmax's maximum and sum.
    var m = NEG;
    var l = 0.0;
    for (var j = lo; j < hi; j++) {
        if (!key_kept(j)) {
            continue;
        }
        var s4 = vec4<f32>(0.0);
        for (var c = 0u; c < d4; c++) {
            s4 += qr[dim(c)] * ld4(1u, kb + j * p.k_stride + 4u * c);
        }
        let s = sum4(s4);
        let mx = max(m, s);
        l = l * exp(m - mx) + exp(s - mx);
        m = mx;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    // delta = Σ p·dp.
    var delta = 0.0;
    for (var j = lo; j < hi; j++) {
        if (!key_kept(j)) {
            continue;
        }
        var s4 = vec4<f32>(0.0);
        var dp4 = vec4<f32>(0.0);
        for (var c = 0u; c < d4; c++) {
            s4 += qr[dim(c)] * ld4(1u, kb + j * p.k_stride + 4u * c);
            dp4 += gr[dim(c)] * ld4(2u, vb + j * p.v_stride + 4u * c);
        }
        delta += exp(sum4(s4) - m) * inv * sum4(dp4);
    }
    // dq = scale·Σ ds·k.
    for (var j = lo; j < hi; j++) {
        if (!key_kept(j)) {
            continue;
        }
        var s4 = vec4<f32>(0.0);
        var dp4 = vec4<f32>(0.0);
        for (var c = 0u; c < d4; c++) {
            s4 += qr[dim(c)] * ld4(1u, kb + j * p.k_stride + 4u * c);
            dp4 += gr[dim(c)] * ld4(2u, vb + j * p.v_stride + 4u * c);
        }
        let pj = exp(sum4(s4) - m) * inv;
        let ds = pj * (sum4(dp4) - delta);
        for (var c = 0u; c < d4; c++) {
            acc[dim(c)] += ds * ld4(1u, kb + j * p.k_stride + 4u * c);
        }
    }
    let ob = p.g_off + row * p.g_stride + h * p.d;
    for (var c = 0u; c < d4; c++) {
        let a = acc[dim(c)] * p.scale;
        dq[ob + 4u * c] = a.x;
        dq[ob + 4u * c + 1u] = a.y;
        dq[ob + 4u * c + 2u] = a.z;
        dq[ob + 4u * c + 3u] = a.w;
    }
    let sb = 3u * (row * p.heads + h);
    stats[sb] = m;
    stats[sb + 1u] = inv;
    stats[sb + 2u] = delta;
}
#else
@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let j = wid.x * WG + lid;
    if (j >= p.skv) {
        return;
    }
    let kvh = wid.y;
    let group = p.heads / p.kv_heads;
    let d4 = p.d / 4u;
    var kr: array<vec4<f32>, D4>;
    var vr: array<vec4<f32>, D4>;
    var dk_acc: array<vec4<f32>, D4>;
    var dv_acc: array<vec4<f32>, D4>;
    let kb = p.k_off + j * p.k_stride + kvh * p.d;
    let vb = p.v_off + j * p.v_stride + kvh * p.d;
    for (var c = 0u; c < d4; c++) {
        kr[dim(c)] = ld4(1u, kb + 4u * c);
        vr[dim(c)] = ld4(2u, vb + 4u * c);
        dk_acc[dim(c)] = vec4<f32>(0.0);
        dv_acc[dim(c)] = vec4<f32>(0.0);
    }
    let kept = key_kept(j);
    for (var g = 0u; g < group; g++) {
        let h = kvh * group + g;
        for (var i = 0u; i < p.sq; i++) {
            let span = key_span(i, 0u, i, 1u);
            if (!kept || j < span.x || j >= span.y) {
                continue;
            }
            let qb = p.q_off + i * p.q_stride + h * p.d;
            let gb = p.do_off + i * p.do_stride + h * p.d;
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            for (var c = 0u; c < d4; c++) {
                s4 += ld4(0u, qb + 4u * c) * kr[dim(c)];
                dp4 += ld4(3u, gb + 4u * c) * vr[dim(c)];
            }
            let sb = 3u * (i * p.heads + h);
            let pij = exp(sum4(s4) * p.scale - stats[sb]) * stats[sb + 1u];
            let ds = pij * (sum4(dp4) - stats[sb + 2u]) * p.scale;
            for (var c = 0u; c < d4; c++) {
                dk_acc[dim(c)] += ds * ld4(0u, qb + 4u * c);
                dv_acc[dim(c)] += pij * ld4(3u, gb + 4u * c);
            }
        }
    }
    let kob = p.g_off + j * p.g_stride + kvh * p.d;
    let vob = p.v2_off + j * p.v2_stride + kvh * p.d;
    for (var c = 0u; c < d4; c++) {
        let a = dk_acc[dim(c)];
        dk[kob + 4u * c] = a.x;
        dk[kob + 4u * c + 1u] = a.y;
        dk[kob + 4u * c + 2u] = a.z;
        dk[kob + 4u * c + 3u] = a.w;
        let b = dv_acc[dim(c)];
        dv[vob + 4u * c] = b.x;
        dv[vob + 4u * c + 1u] = b.y;
        dv[vob + 4u * c + 2u] = b.z;
        dv[vob + 4u * c + 3u] = b.w;
    }
}
#endif
