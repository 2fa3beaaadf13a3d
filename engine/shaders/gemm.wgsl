// y = act(x·Wᵀ + b) (or y += …), W in PyTorch (out, in) layout, stored as f32/f16/bf16, f32 accumulation.
//
// Tiled path for M > 8. Each workgroup owns ROWS rows of x and WG·4 output columns; each invocation a
// vec4 of columns. The x reads are the same address across the workgroup (uniform), which software
// rasterizers turn into one broadcast load; each W row is streamed once per ROWS rows.
//
// GLU == 1 (gated linear unit, SwiGLU with ACT = SiLU): W holds 2N rows, the gate's N then the up
// projection's N (two layers stacked at load), b holds 2N values, and
//   y[:, j] = act(x·W[j]ᵀ + b[j]) · (x·W[N + j]ᵀ + b[N + j])
// so each invocation accumulates its columns' gate and up rows side by side, and the MLP's product
// never makes a round trip through memory.
//
// NORM != 0 fuses the norm before the layer (1 LayerNorm, 2 RMSNorm): each x row is normalized as
// it is read, x̂ = (x − mean)·inv [· nw] [+ nb] [· (1 + scale) + shift] (NAFFINE, NBIAS, NMOD: the
// norm kernel's LayerNorm / RMSNorm / AdaLN, same two-pass statistics), so the normed rows never
// make a round trip through memory and the norm costs no dispatch. A prologue computes each of the
// workgroup's rows' mean and inverse deviation (all rows in one shared-memory tree). With FLAG it
// raises flags[flag_slot] when a row's sum of squares is not finite, as the norm kernel does.
//
// Defines: WG, ROWS, RG (row groups of the split-K path), WDT (weight dtype), BIAS, ACT, ACCUM (add
// into y instead of overwriting), GLU,
// NORM, NAFFINE, NBIAS, NMOD, FLAG,
// SMALL (split-K path for M <= 8, below), XVEC (x offset and row stride are multiples of 4, so x is
// read as vec4: on lavapipe this alone is 1.6× faster than scalar reads), W_BINDING (= 2).

#include "common.wgsl"

#include "gemm_params.wgsl"

#if XVEC
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;

fn x_at(i: u32) -> f32 {
    return x[i / 4u][i % 4u];
}

fn x_len() -> u32 {
    return arrayLength(&x) * 4u;
}

fn load_x8_full(i: u32) -> mat2x4<f32> {
    let q = i / 4u;
    return mat2x4<f32>(x[q], x[q + 1u]);
}
#else
@group(0) @binding(1) var<storage, read> x: array<f32>;

fn x_at(i: u32) -> f32 {
    return x[i];
}

fn x_len() -> u32 {
    return arrayLength(&x);
}

fn load_x8_full(i: u32) -> mat2x4<f32> {
    return mat2x4<f32>(vec4<f32>(x[i], x[i + 1u], x[i + 2u], x[i + 3u]),
                       vec4<f32>(x[i + 4u], x[i + 5u], x[i + 6u], x[i + 7u]));
}
#endif
#include "weights.wgsl"
#include "gemm_epilogue.wgsl"

// Rows whose statistics an invocation keeps (its workgroup's ROWS, or its row group's 8 on the
// split-K path), in groups of four (one vec4 per group through the reduction tree), and the lanes
// that share them: KS invocations per row group split K between them.
#if SMALL
const NROWS: u32 = 8u;
const KS: u32 = WG / RG;
#else
const NROWS: u32 = ROWS;
const KS: u32 = WG;
#endif
const NR4: u32 = (NROWS + 3u) / 4u;

// Eight x values of `row` from column 8·c. The last chunk of a row whose length is not a multiple
// of 8 is zero-filled past k (W rows are zero-padded, but x may hold anything there, even NaN).
fn load_x8(row: u32, c: u32, tail: bool) -> mat2x4<f32> {
    let base = xo + row * p.x_stride + c * 8u;
    if (!tail) {
        return load_x8_full(base);
    }
    let last = x_len() - 1u;
    let k0 = c * 8u;
    let v0 = vec4<f32>(select(0.0, x_at(min(base, last)), k0 < p.k),
                       select(0.0, x_at(min(base + 1u, last)), k0 + 1u < p.k),
                       select(0.0, x_at(min(base + 2u, last)), k0 + 2u < p.k),
                       select(0.0, x_at(min(base + 3u, last)), k0 + 3u < p.k));
    let v1 = vec4<f32>(select(0.0, x_at(min(base + 4u, last)), k0 + 4u < p.k),
                       select(0.0, x_at(min(base + 5u, last)), k0 + 5u < p.k),
                       select(0.0, x_at(min(base + 6u, last)), k0 + 6u < p.k),
                       select(0.0, x_at(min(base + 7u, last)), k0 + 7u < p.k));
    return mat2x4<f32>(v0, v1);
}

// The eight values of `a` (row `row`, columns 8·c…) through the fused norm with this row's
// statistics `st` = (mean, inv). Past k (the tail) the values stay zero: W is zero-padded there.
fn normed(a: mat2x4<f32>, row: u32, st: vec2<f32>, c: u32, tail: bool) -> mat2x4<f32> {
#if NORM
    var out = a;
    let k0 = c * 8u;
    for (var i = 0u; i < 8u; i++) {
        let v = norm_value(a[i / 4u][i % 4u], row, min(k0 + i, p.k - 1u), st);
        out[i / 4u][i % 4u] = select(v, 0.0, tail && k0 + i >= p.k);
    }
    return out;
#else
    return a;
#endif
}

fn dot8(a: mat2x4<f32>, b: mat2x4<f32>) -> f32 {
    return dot(a[0], b[0]) + dot(a[1], b[1]);
}

// Element offsets of the four W rows this invocation reads, from row `first` on (clamped: columns
// past n are computed from the last row and never stored).
fn w_rows_from(n0: u32, first: u32) -> vec4<u32> {
    let last = p.n - 1u;
    return vec4<u32>(
        wo + (first + min(n0, last)) * p.w_stride,
        wo + (first + min(n0 + 1u, last)) * p.w_stride,
        wo + (first + min(n0 + 2u, last)) * p.w_stride,
        wo + (first + min(n0 + 3u, last)) * p.w_stride);
}

fn w_rows(n0: u32) -> vec4<u32> {
    return w_rows_from(n0, 0u);
}

#if NORM
#if SMALL == 0
var<workgroup> part: array<vec4<f32>, WG * NR4>;
#else
const MAX_M: u32 = 8u;
var<workgroup> part: array<vec4<f32>, WG * MAX_M>;
#endif

// The totals of `v` over the KS lanes of this invocation's row group, for every lane (uniform
// control flow: barriers).
fn reduce_rows(v: array<vec4<f32>, NR4>, lid: u32) -> array<vec4<f32>, NR4> {
    let lane = lid % KS;
    for (var g = 0u; g < NR4; g++) {
        part[g * WG + lid] = v[g];
    }
    workgroupBarrier();
    for (var s = KS / 2u; s > 0u; s >>= 1u) {
        if (lane < s) {
            for (var g = 0u; g < NR4; g++) {
                part[g * WG + lid] += part[g * WG + lid + s];
            }
        }
        workgroupBarrier();
    }
    var out: array<vec4<f32>, NR4>;
    for (var g = 0u; g < NR4; g++) {
        out[g] = part[g * WG + lid - lane];
    }
    workgroupBarrier();
    return out;
}

// (mean, inverse deviation) of rows m0 .. m0 + NROWS (clamped to the last row), two-pass like the
// norm kernel: the mean first, then the centred squares.
fn row_stats(m0: u32, lid: u32) -> array<vec2<f32>, NROWS> {
    let n = f32(p.k);
    let lane = lid % KS;
    var mean: array<vec4<f32>, NR4>;
#if NORM == 1
    var s: array<vec4<f32>, NR4>;
    for (var c = lane; c < p.k; c += KS) {
        for (var r = 0u; r < NROWS; r++) {
            s[r / 4u][r % 4u] += x_at(xo + min(m0 + r, p.m - 1u) * p.x_stride + c);
        }
    }
    let sums = reduce_rows(s, lid);
    for (var g = 0u; g < NR4; g++) {
        mean[g] = sums[g] / n;
    }
#endif
    var q: array<vec4<f32>, NR4>;
    for (var c = lane; c < p.k; c += KS) {
        for (var r = 0u; r < NROWS; r++) {
            let d = x_at(xo + min(m0 + r, p.m - 1u) * p.x_stride + c) - mean[r / 4u][r % 4u];
            q[r / 4u][r % 4u] += d * d;
        }
    }
    let squares = reduce_rows(q, lid);
    var st: array<vec2<f32>, NROWS>;
    var bad = false;
    for (var r = 0u; r < NROWS; r++) {
        let sq = squares[r / 4u][r % 4u];
        // By the bits: an all-ones exponent is an infinity or a NaN.
        bad = bad || (bitcast<u32>(sq) & 0x7f800000u) == 0x7f800000u;
        st[r] = vec2<f32>(mean[r / 4u][r % 4u], inverseSqrt(sq / n + p.eps));
    }
#if FLAG
    if (lane == 0u && bad) {
        atomicOr(&flags[p.flag_slot], 0x3f800000u);
    }
#endif
    return st;
}
#else
fn row_stats(m0: u32, lid: u32) -> array<vec2<f32>, NROWS> {
    var st: array<vec2<f32>, NROWS>;
    return st;
}
#endif

#if SMALL == 0
// One 8-wide chunk of K for all ROWS rows. `tail` is a constant at each call site, so the main loop
// carries no per-chunk branch.
fn chunk(acc: ptr<function, array<vec4<f32>, ROWS>>, st: array<vec2<f32>, NROWS>, m0: u32, wr: vec4<u32>, c: u32,
         tail: bool) {
    let e = c * 8u;
    let b0 = load_w8(wr.x + e);
    let b1 = load_w8(wr.y + e);
    let b2 = load_w8(wr.z + e);
    let b3 = load_w8(wr.w + e);
    for (var r = 0u; r < ROWS; r++) {
        let row = min(m0 + r, p.m - 1u);
        let a = normed(load_x8(row, c, tail), row, st[r], c, tail);
        (*acc)[r] += vec4<f32>(dot8(a, b0), dot8(a, b1), dot8(a, b2), dot8(a, b3));
    }
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    set_batch(wid.z);
    let n0 = (wid.x * WG + lid) * 4u;
    let m0 = wid.y * ROWS;
    let wr = w_rows(n0);
    let full = p.k / 8u;
    let st = row_stats(m0, lid);
    var acc: array<vec4<f32>, ROWS>;
    for (var c = 0u; c < full; c++) {
        chunk(&acc, st, m0, wr, c, false);
    }
    if (full * 8u < p.k) {
        chunk(&acc, st, m0, wr, full, true);
    }
    var up: array<vec4<f32>, ROWS>;
#if GLU
    // The up projection's rows, a second sweep over the same x rows (still in cache).
    let wu = w_rows_from(n0, p.n);
    for (var c = 0u; c < full; c++) {
        chunk(&up, st, m0, wu, c, false);
    }
    if (full * 8u < p.k) {
        chunk(&up, st, m0, wu, full, true);
    }
#endif
    for (var r = 0u; r < ROWS; r++) {
        for (var j = 0u; j < 4u; j++) {
            store(m0 + r, n0 + j, acc[r][j], up[r][j]);
        }
    }
}
#else
// Split-K path for few rows (M <= 8·RG: GEMV and the action expert's short sequences): each
// workgroup owns four output columns for all rows, so every W element is read from memory once
// per dispatch and N / 4 workgroups fill a large GPU. Its invocations form RG row groups of 8
// rows; the KS = WG / RG lanes of a group stride over K (contiguous W reads across the lanes, the
// same W chunk for every group: one cached load) and a shared-memory tree per group adds up their
// partial sums. RG = 1 is the GEMV shape (lavapipe), RG = 8 with 128 invocations covers 64 rows.
#if NORM == 0
const MAX_M: u32 = 8u;
var<workgroup> part: array<vec4<f32>, WG * MAX_M>;
#endif
// Outputs each invocation stores: 8·RG rows × 4 columns over WG invocations.
const NOUT: u32 = (32u * RG + WG - 1u) / WG;

// This invocation's partial sums of its group's rows g0 .. g0 + m over its chunks of K, for the
// four W rows `wr`.
fn partial(wr: vec4<u32>, st: array<vec2<f32>, NROWS>, g0: u32, m: u32, lid: u32) -> array<vec4<f32>, MAX_M> {
    let chunks = (p.k + 7u) / 8u;
    let full = p.k / 8u;
    var acc: array<vec4<f32>, MAX_M>;
    for (var c = lid % KS; c < chunks; c += KS) {
        let e = c * 8u;
        let b0 = load_w8(wr.x + e);
        let b1 = load_w8(wr.y + e);
        let b2 = load_w8(wr.z + e);
        let b3 = load_w8(wr.w + e);
        for (var r = 0u; r < m; r++) {
            let a = normed(load_x8(g0 + r, c, c >= full), g0 + r, st[r], c, c >= full);
            acc[r] += vec4<f32>(dot8(a, b0), dot8(a, b1), dot8(a, b2), dot8(a, b3));
        }
    }
    return acc;
}

// Every row group's totals of its lanes' `acc`, then this invocation's NOUT outputs (output e =
// lid + i·WG: row e / 4, column e % 4). Uniform control flow (barriers).
fn totals(acc: array<vec4<f32>, MAX_M>, lid: u32) -> array<f32, NOUT> {
    let lane = lid % KS;
    for (var r = 0u; r < MAX_M; r++) {
        part[r * WG + lid] = acc[r];
    }
    workgroupBarrier();
    for (var s = KS / 2u; s > 0u; s >>= 1u) {
        if (lane < s) {
            for (var r = 0u; r < MAX_M; r++) {
                part[r * WG + lid] += part[r * WG + lid + s];
            }
        }
        workgroupBarrier();
    }
    var out: array<f32, NOUT>;
    for (var i = 0u; i < NOUT; i++) {
        let e = min(lid + i * WG, 32u * RG - 1u);
        let row = e / 4u;
        out[i] = part[(row % MAX_M) * WG + (row / MAX_M) * KS][e % 4u];
    }
    workgroupBarrier();
    return out;
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    set_batch(wid.z);
    let n0 = wid.x * 4u;
    // The row count as the loop bound, but not recognizably a uniform: Mesa 22.3's lavapipe inlines
    // uniforms that bound loops and recompiles the shader for them at every dispatch, leaking the
    // code (11 MiB and ~4 ms per control step of the tiny preset). `8·RG + lid` is at least
    // 8·RG >= p.m (the launcher's bound), so this is p.m; no compiler can fold it away.
    let m = min(p.m, MAX_M * RG + lid);
    // This invocation's row group: rows g0 .. g0 + mg.
    let g0 = (lid / KS) * MAX_M;
    let mg = min(m - min(m, g0), MAX_M);
    let st = row_stats(g0, lid);
    let gate = totals(partial(w_rows(n0), st, g0, mg, lid), lid);
    var up: array<f32, NOUT>;
#if GLU
    up = totals(partial(w_rows_from(n0, p.n), st, g0, mg, lid), lid);
#endif
    for (var i = 0u; i < NOUT; i++) {
        let e = lid + i * WG;
        if (e < p.m * 4u) {
            store(e / 4u, n0 + e % 4u, gate[i], up[i]);
        }
    }
}
#endif
