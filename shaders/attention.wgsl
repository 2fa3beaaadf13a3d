// Multi-head attention with an online (flash-style) softmax in f32, one workgroup per
// (query row, head). Keys are visited in chunks of WG: each invocation scores one key of the chunk,
// the chunk maximum rescales the running sum and the output accumulators, and each invocation owns
// output dimensions d ≡ lid (mod WG). Nothing of size S_kv is ever materialized.
//
// Masking: the query row attends to keys [lo, hi) where
//   lo, hi = 0, S_kv                          by default (bidirectional / cross-attention),
//   lo, hi = ranges[2·row], ranges[2·row+1]   with RANGES (segments: one image per segment),
//   hi = min(hi, row + causal_shift + 1)       with CAUSAL,
// and with KEYMASK only keys whose mask[j] != 0 (key padding). A row with no key outputs zeros.
// GQA: query head h reads KV head h / (heads / kv_heads).
// Defines: WG, MAX_D (multiple of WG, >= head_dim), CAUSAL, RANGES, KEYMASK.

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

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
#if RANGES
@group(0) @binding(5) var<storage, read> ranges: array<u32>;
#endif
#if KEYMASK
@group(0) @binding(6) var<storage, read> keymask: array<u32>;
#endif

const PER: u32 = MAX_D / WG;
const NEG_INF: f32 = -3.0e38;

var<workgroup> qs: array<f32, MAX_D>;
var<workgroup> ps: array<f32, WG>;
var<workgroup> red: array<f32, WG>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x;
    let h = wid.y;
    let kvh = h / (p.heads / p.kv_heads);
    let qb = p.q_off + row * p.q_stride + h * p.d;
    for (var d = lid; d < p.d; d += WG) {
        qs[d] = q[qb + d] * p.scale;
    }
    var lo = 0u;
    var hi = p.skv;
#if RANGES
    lo = ranges[2u * row];
    hi = min(ranges[2u * row + 1u], p.skv);
#endif
#if CAUSAL
    hi = min(hi, row + p.causal_shift + 1u);
#endif
    workgroupBarrier();

    let kb = p.k_off + kvh * p.d;
    let vb = p.v_off + kvh * p.d;
    var m = NEG_INF;       // running maximum (finite sentinel: no inf arithmetic on any backend)
    var l = 0.0;           // this invocation's share of the running denominator
    var acc: array<f32, PER>;
    for (var base = lo; base < hi; base += WG) {
        let j = base + lid;
        var s = NEG_INF;
        var live = j < hi;
#if KEYMASK
        live = live && keymask[min(j, p.skv - 1u)] != 0u;
#endif
        if (live) {
            let kr = kb + j * p.k_stride;
            var dot = 0.0;
            for (var d = 0u; d < p.d; d++) {
                dot += qs[d] * k[kr + d];
            }
            s = dot;
        }
        // Chunk maximum through a shared-memory tree.
        red[lid] = s;
        workgroupBarrier();
        for (var w = WG / 2u; w > 0u; w >>= 1u) {
            if (lid < w) {
                red[lid] = max(red[lid], red[lid + w]);
            }
            workgroupBarrier();
        }
        let m_new = max(m, red[0]);
        let alpha = exp(m - m_new);
        let pj = select(0.0, exp(s - m_new), live);
        ps[lid] = pj;
        l = l * alpha + pj;
        m = m_new;
        workgroupBarrier();
        let n = min(WG, hi - base);
        for (var i = 0u; i < PER; i++) {
            let d = lid + i * WG;
            var a = acc[i] * alpha;
            if (d < p.d) {
                for (var t = 0u; t < n; t++) {
                    a += ps[t] * v[vb + (base + t) * p.v_stride + d];
                }
            }
            acc[i] = a;
        }
        workgroupBarrier();
    }
    // Total denominator.
    red[lid] = l;
    workgroupBarrier();
    for (var w = WG / 2u; w > 0u; w >>= 1u) {
        if (lid < w) {
            red[lid] += red[lid + w];
        }
        workgroupBarrier();
    }
    let total = red[0];
    let inv = select(0.0, 1.0 / total, total > 0.0);
    let ob = p.o_off + row * p.o_stride + h * p.d;
    for (var i = 0u; i < PER; i++) {
        let d = lid + i * WG;
        if (d < p.d) {
            o[ob + d] = acc[i] * inv;
        }
    }
}
