// Rotary embedding, rotate-half convention, in place: for each row s, head h and pair j < D/2,
//   (a, b) = (x[j], x[j + D/2]);  x[j] = a·cos − b·sin;  x[j + D/2] = b·cos + a·sin
// with cos/sin from per-row tables of D/2 angles. The tables carry the geometry: the vision tower's
// 2-D (row, col) RoPE and the text model's interleaved MRoPE differ only in how the host fills them.
// Defines: WG.

struct Params {
    rows: u32,
    heads: u32,
    half: u32,
    x_off: u32,
    x_stride: u32,
    head_stride: u32,
    t_off: u32,
    t_stride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let row = gid.y + gid.z * 65535u;
    if (j >= p.half * p.heads || row >= p.rows) {
        return;
    }
    let h = j / p.half;
    let i = j % p.half;
    let t = p.t_off + row * p.t_stride + i;
    let c = cos_t[t];
    let s = sin_t[t];
    let base = p.x_off + row * p.x_stride + h * p.head_stride + i;
    let a = x[base];
    let b = x[base + p.half];
    x[base] = a * c - b * s;
    x[base + p.half] = b * c + a * s;
}
