// Rotary embedding, rotate-half convention, in place: for each row s, head h and pair j < D/2,
//   (a, b) = (x[j], x[j + D/2]);  x[j] = a·cos − b·sin;  x[j + D/2] = b·cos + a·sin
// with cos/sin from per-row tables of D/2 angles. The tables carry the geometry: the vision tower's
// 2-D (row, col) RoPE and the text model's interleaved MRoPE differ only in how the host fills them.
//
// NORM == 1 first RMS-normalizes each head (Qwen3's q_norm / k_norm): x ← x / sqrt(mean(x²) + eps)
// · w, with w = nq for the first q_heads heads and nk for the rest, so q and k (adjacent columns of
// one q | k | v projection) are normed and rotated by one dispatch. One invocation owns one (row,
// head): it reads the head once for its sum of squares and once to rotate, with no barrier.
// Defines: WG, NORM.

#params

@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;
#if NORM
@group(0) @binding(4) var<storage, read> nq: array<f32>;
@group(0) @binding(5) var<storage, read> nk: array<f32>;

fn norm_weight(h: u32, i: u32) -> f32 {
    if (h < p.q_heads) {
        return nq[p.nq_off + i];
    }
    return nk[p.nk_off + i];
}
#endif

fn rotate(base: u32, t: u32, a: f32, b: f32) {
    let c = cos_t[t];
    let s = sin_t[t];
    x[base] = a * c - b * s;
    x[base + p.half] = b * c + a * s;
}

#if NORM == 0
@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let row = gid.y + gid.z * 65535u;
    if (j >= p.half * p.heads || row >= p.rows) {
        return;
    }
    let h = j / p.half;
    let i = j % p.half;
    let base = p.x_off + row * p.x_stride + h * p.head_stride + i;
    rotate(base, p.t_off + row * p.t_stride + i, x[base], x[base + p.half]);
}
#else
@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let h = gid.x;
    let row = gid.y + gid.z * 65535u;
    if (h >= p.heads || row >= p.rows) {
        return;
    }
    let head = p.x_off + row * p.x_stride + h * p.head_stride;
    let d = 2u * p.half;
    var q = 0.0;
    for (var i = 0u; i < d; i++) {
        let v = x[head + i];
        q += v * v;
    }
    let inv = inverseSqrt(q / f32(d) + p.eps);
    for (var i = 0u; i < p.half; i++) {
        let a = x[head + i] * inv * norm_weight(h, i);
        let b = x[head + i + p.half] * inv * norm_weight(h, i + p.half);
        rotate(head + i, p.t_off + row * p.t_stride + i, a, b);
    }
}
#endif
