// Multi-head attention with an online (flash-style) softmax in f32.
//
// One workgroup per (block of WG query rows, head); one invocation per query row, holding its q row
// and output accumulator privately. The workgroup walks the union of its rows' key ranges (given per
// block by the host) in tiles of BK keys: every invocation reads the same K and V rows at the same
// time (one broadcast load on software rasterizers, an L1 broadcast on GPUs), scores the tile against
// its own row, rescales its accumulator once per tile by the change of its running maximum, and
// accumulates p·V. No barriers, no workgroup memory, no S_kv-sized buffers.
//
// Masks (RANGES, CAUSAL, KEYMASK): attention_mask.wgsl. A row with no key outputs zeros.
// GQA: query head h reads KV head h / (heads / kv_heads). head_dim is a multiple of 4: rows are
// processed as vec4, which also keeps the loop count per invocation low (llvmpipe stops every loop
// of an invocation after 65535 iterations in total; the launcher refuses shapes beyond that).
// Defines: WG, MAX_D (>= head_dim, multiple of 4), BK (keys per tile), CAUSAL, RANGES, KEYMASK.

#params

@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
#include "attention_mask.wgsl"

const NEG: f32 = -3.0e38; // finite "minus infinity": no inf arithmetic on any backend
const D4: u32 = MAX_D / 4u;

// The private rows are indexed through `dim`, a clamp that is the identity here (c < d / 4 <= D4).
// Without it, a shader module created without bounds checks (release builds) lets llvmpipe's LLVM
// read the loops' trip counts off the array sizes and unroll them all: the module with head_dim
// 128 compiled in 54 s instead of 2.8 s (docs/DESIGN.md, "Testing"). The results are the same.
fn dim(c: u32) -> u32 {
    return min(c, D4 - 1u);
}

fn k4(i: u32) -> vec4<f32> {
    return vec4<f32>(k[i], k[i + 1u], k[i + 2u], k[i + 3u]);
}

fn v4(i: u32) -> vec4<f32> {
    return vec4<f32>(v[i], v[i + 1u], v[i + 2u], v[i + 3u]);
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x * WG + lid;
    let h = wid.y;
    let live_row = row < p.sq;
    let r = min(row, p.sq - 1u);
    let kvh = h / (p.heads / p.kv_heads);
    let d = p.d;

    // This row's key range and the block's union (the loop bounds, the same for the workgroup).
    let span = key_span(r, wid.x, wid.x * WG, WG);
    let lo = span.x;
    let hi = span.y;
    let span_lo = span.z;
    let span_hi = span.w;

    let d4 = d / 4u;
    var qr: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    let qb = p.q_off + r * p.q_stride + h * d;
    for (var c = 0u; c < d4; c++) {
        let i = qb + 4u * c;
        qr[dim(c)] = vec4<f32>(q[i], q[i + 1u], q[i + 2u], q[i + 3u]) * p.scale;
        acc[dim(c)] = vec4<f32>(0.0);
    }
    var m = NEG;
    var l = 0.0;
    var sc: array<f32, BK>;
    let kb = p.k_off + kvh * d;
    let vb = p.v_off + kvh * d;
    for (var base = span_lo; base < span_hi; base += BK) {
        let n = min(BK, span_hi - base);
        var mx = m;
        for (var t = 0u; t < n; t++) {
            let j = base + t;
            var visible = j >= lo && j < hi;
            visible = visible && key_kept(j);
            let kr = kb + j * p.k_stride;
            var dot4 = vec4<f32>(0.0);
            for (var c = 0u; c < d4; c++) {
                dot4 += qr[dim(c)] * k4(kr + 4u * c);
            }
            let dot = dot4.x + dot4.y + dot4.z + dot4.w;
            sc[t] = select(NEG, dot, visible);
            mx = max(mx, sc[t]);
        }
        let alpha = exp(m - mx);
        l *= alpha;
        for (var c = 0u; c < d4; c++) {
            acc[dim(c)] *= alpha;
        }
        for (var t = 0u; t < n; t++) {
            let pt = select(0.0, exp(sc[t] - mx), sc[t] > NEG);
            l += pt;
            let vr = vb + (base + t) * p.v_stride;
            for (var c = 0u; c < d4; c++) {
                acc[dim(c)] += pt * v4(vr + 4u * c);
            }
        }
        m = mx;
    }
    if (live_row) {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let ob = p.o_off + row * p.o_stride + h * d;
        for (var c = 0u; c < d4; c++) {
            let a = acc[dim(c)] * inv;
            o[ob + 4u * c] = a.x;
            o[ob + 4u * c + 1u] = a.y;
            o[ob + 4u * c + 2u] = a.z;
            o[ob + 4u * c + 3u] = a.w;
        }
    }
}
