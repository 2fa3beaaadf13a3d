// Multi-head attention for hardware GPUs, flash style: o = softmax(q·kᵀ·scale + mask)·v per head,
// the same computation (and masks) as attention.wgsl, shaped for GPUs.
//
// Why this shape:
// * One workgroup per (block of BQ query rows, head). Its BQ·DB query values are staged once in
//   workgroup memory; K and V are walked in tiles of BK keys staged there too (coalesced loads:
//   consecutive invocations read consecutive elements of a row), so each K/V element is read
//   from global memory once per workgroup instead of once per query row.
// * LANES = WG / BQ invocations share a query row: each scores every LANES-th key of the tile, and
//   owns DB / LANES of the row's output dimensions for P·V. The row's running maximum and sum go
//   through workgroup memory, so every lane of a row holds the same softmax state.
// * An online softmax (running maximum, rescaled accumulators): no S_kv-sized buffer, one pass.
// * head_dim is bucketed (DB = 64, 128, 256, a compile-time constant): every loop has a constant
//   trip count, and elements past the real head_dim are zero in the tiles.
//
// Fused before the scores (so the projections' q and k are read as they are):
//   QKNORM: each q and k head RMS-normalized with its own weight (nq, nk), as Qwen3's q_norm /
//           k_norm: x ← x / sqrt(mean(x²) + eps) · w;
//   ROPE:   each q and k head rotated (rotate-half) by the angles of its row's position, from
//           per-row cos / sin tables of head_dim / 2 (query row i and key row j are positions i
//           and j, as for the text model's and the vision tower's self-attention).
// QPROJ: the queries are projected here from the layer's input rows xin (f32, K_in wide), through
//   the norm before the layer (LayerNorm without weights, AdaLN-modulated with NMOD, raising the
//   flag with FLAG, as the GEMM prologue does) and W_q (rows h·d.., stored as WDT) + b_q: each
//   workgroup computes its own head's q columns, so the q GEMM costs no dispatch (the DiT's
//   cross-attention, whose K/V are projected once per control step).
// Masks as attention.wgsl (attention_mask.wgsl; the host's unions are per block of BQ rows); GQA:
// query head h reads KV head h / (heads / kv_heads). A row with no key outputs zeros.
// SPLIT ≥ 2 (split-KV, for shapes whose query blocks × heads cannot fill the GPU, the DiT's; 0: none):
//   workgroup z of the grid's SPLIT walks only the z-th of SPLIT consecutive runs of key tiles
//   of the block's span, and writes its unnormalized accumulators with the row's running
//   maximum and sum to `part` (d + 2 values per (z, row, head)) instead of o; the COMBINE entry
//   (COMBINE = 1, a second dispatch) rescales the SPLIT partials to their common maximum and
//   writes o = Σ acc_z·e^(m_z − m) / Σ l_z·e^(m_z − m).
// Defines: DB, BQ, BK, WG, CAUSAL, RANGES, KEYMASK, QKNORM, ROPE, QPROJ (with WDT, NMOD, FLAG),
// SPLIT, COMBINE.

#params

#if COMBINE
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
@group(0) @binding(16) var<storage, read> part: array<f32>;

const NEG: f32 = -3.0e38;

// One invocation per (row, head, dimension) of o.
@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    let d = p.d;
    if (e >= p.sq * p.heads * d) {
        return;
    }
    let c = e % d;
    let rh = e / d;
    let stride = p.sq * p.heads * (d + 2u);
    var m = NEG;
    for (var z = 0u; z < SPLIT; z++) {
        m = max(m, part[z * stride + rh * (d + 2u) + d]);
    }
    var l = 0.0;
    var acc = 0.0;
    for (var z = 0u; z < SPLIT; z++) {
        let b = z * stride + rh * (d + 2u);
        let w = select(0.0, exp(part[b + d] - m), part[b + d] > NEG);
        l += part[b + d + 1u] * w;
        acc += part[b + c] * w;
    }
    let row = rh / p.heads;
    let h = rh % p.heads;
    o[p.o_off + row * p.o_stride + h * d + c] = select(0.0, acc / l, l > 0.0);
}
#else
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
#if SPLIT
@group(0) @binding(16) var<storage, read_write> part: array<f32>;
#else
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
#endif
#include "attention_mask.wgsl"
#if ROPE
@group(0) @binding(7) var<storage, read> cos_t: array<f32>;
@group(0) @binding(8) var<storage, read> sin_t: array<f32>;
#endif
#if QKNORM
@group(0) @binding(9) var<storage, read> nq: array<f32>;
@group(0) @binding(10) var<storage, read> nk: array<f32>;
#endif

#if QPROJ
@group(0) @binding(11) var<storage, read> xin: array<f32>;
#include "weights.wgsl"
@group(0) @binding(13) var<storage, read> bq: array<f32>;
#if NMOD
@group(0) @binding(14) var<storage, read> md: array<f32>;
#endif
#if FLAG
@group(0) @binding(15) var<storage, read_write> flags: array<atomic<u32>>;
#endif
#endif

const NEG: f32 = -3.0e38; // finite "minus infinity": no inf arithmetic on any backend
const LANES: u32 = WG / BQ;
const DL: u32 = DB / LANES; // output dimensions per lane
const D4: u32 = DB / 4u;

var<workgroup> qs: array<vec4<f32>, BQ * D4>;
var<workgroup> ks: array<vec4<f32>, BK * D4>;
var<workgroup> vs: array<vec4<f32>, BK * D4>;
var<workgroup> ps: array<f32, BQ * BK>;
var<workgroup> red: array<f32, WG>;
// One inverse RMS per staged row (BK >= BQ in every geometry).
var<workgroup> inv_s: array<f32, BK>;
#if QPROJ
var<workgroup> stat_s: array<vec2<f32>, BQ>;
#endif

fn tile_get(t: u32, row: u32, c: u32) -> f32 {
    if (t == 0u) {
        return qs[row * D4 + c / 4u][c % 4u];
    }
    return ks[row * D4 + c / 4u][c % 4u];
}

fn tile_set(t: u32, row: u32, c: u32, val: f32) {
    if (t == 0u) {
        qs[row * D4 + c / 4u][c % 4u] = val;
    } else {
        ks[row * D4 + c / 4u][c % 4u] = val;
    }
}

// The per-head norm and rotation of `rows` staged rows of tile t (0: q, 1: k) whose first row is
// sequence position `pos0` (positions clamped to `last`: rows past the sequence are computed, never
// used). Uniform control flow (barriers).
fn prepare(t: u32, rows: u32, pos0: u32, last: u32, tid: u32) {
#if QKNORM || ROPE
    let half = p.d / 2u;
#if QKNORM
    if (tid < rows) {
        var s = 0.0;
        for (var c = 0u; c < DB; c++) {
            let x = tile_get(t, tid, c);
            s += x * x;
        }
        inv_s[tid] = inverseSqrt(s / f32(p.d) + p.eps);
    }
    workgroupBarrier();
#endif
    for (var e = tid; e < rows * (DB / 2u); e += WG) {
        let row = e / (DB / 2u);
        let i = e % (DB / 2u);
        if (i < half) {
            var a = tile_get(t, row, i);
            var b = tile_get(t, row, i + half);
#if QKNORM
            let inv = inv_s[row];
            if (t == 0u) {
                a *= inv * nq[p.nq_off + i];
                b *= inv * nq[p.nq_off + i + half];
            } else {
                a *= inv * nk[p.nk_off + i];
                b *= inv * nk[p.nk_off + i + half];
            }
#endif
#if ROPE
            let ti = p.t_off + min(pos0 + row, last) * p.t_stride + i;
            let c = cos_t[ti];
            let s = sin_t[ti];
            let ra = a * c - b * s;
            let rb = b * c + a * s;
            a = ra;
            b = rb;
#endif
            tile_set(t, row, i, a);
            tile_set(t, row, i + half, b);
        }
    }
    workgroupBarrier();
#endif
}

// Rows `base ..` of a K or V head into a tile (zero past `count` rows and past head_dim).
fn stage(dst: u32, base: u32, count: u32, off: u32, stride: u32, tid: u32) {
    for (var e = tid; e < BK * DB; e += WG) {
        let row = e / DB;
        let c = e % DB;
        let ok = row < count && c < p.d;
        var val = 0.0;
        if (dst == 0u) {
            val = k[select(0u, off + (base + row) * stride + c, ok)];
        } else {
            val = v[select(0u, off + (base + row) * stride + c, ok)];
        }
        val = select(0.0, val, ok);
        if (dst == 0u) {
            ks[row * D4 + c / 4u][c % 4u] = val;
        } else {
            vs[row * D4 + c / 4u][c % 4u] = val;
        }
    }
}

// The total (or maximum) over the LANES invocations of this invocation's row.
fn row_reduce(x: f32, tid: u32, is_max: bool) -> f32 {
    red[tid] = x;
    workgroupBarrier();
    let first = (tid / LANES) * LANES;
    var t = red[first];
    for (var i = 1u; i < LANES; i++) {
        let y = red[first + i];
        t = select(t + y, max(t, y), is_max);
    }
    workgroupBarrier();
    return t;
}

#if QPROJ
// The normed input value of row `row` (clamped to the sequence), feature k, with the row's
// (mean, inverse deviation).
fn x_normed(row: u32, k: u32, st: vec2<f32>) -> f32 {
    var v = (xin[p.x_off + row * p.x_stride + k] - st.x) * st.y;
#if NMOD
    let mrow = select(0u, (row / max(p.mod_group, 1u)) * p.mod_stride, p.mod_stride != 0u);
    v = v * (1.0 + md[p.scale_off + mrow + k]) + md[p.shift_off + mrow + k];
#endif
    return v;
}

// q of head h for the block's rows: the input's norm statistics (LANES invocations per row, two
// passes, like the norm kernel), then q[r][c] = x̂[r]·W_q[h·d + c] + b_q[h·d + c] into qs.
fn project_q(r0: u32, h: u32, tid: u32) {
    let lr = tid / LANES;
    let lane = tid % LANES;
    let row = min(r0 + lr, p.sq - 1u);
    let base = p.x_off + row * p.x_stride;
    let n = f32(p.k_in);
    var s = 0.0;
    for (var c = lane; c < p.k_in; c += LANES) {
        s += xin[base + c];
    }
    let mean = row_reduce(s, tid, false) / n;
    var q2 = 0.0;
    for (var c = lane; c < p.k_in; c += LANES) {
        let d = xin[base + c] - mean;
        q2 += d * d;
    }
    let sq2 = row_reduce(q2, tid, false);
    if (lane == 0u) {
        stat_s[lr] = vec2<f32>(mean, inverseSqrt(sq2 / n + p.n_eps));
#if FLAG
        if ((bitcast<u32>(sq2) & 0x7f800000u) == 0x7f800000u) {
            atomicOr(&flags[p.flag_slot], 0x3f800000u);
        }
#endif
    }
    workgroupBarrier();
    for (var e = tid; e < BQ * DB; e += WG) {
        let qr = e / DB;
        let c = e % DB;
        var acc = 0.0;
        if (c < p.d) {
            let r = min(r0 + qr, p.sq - 1u);
            let st = stat_s[qr];
            let wrow = p.w_off + (h * p.d + c) * p.w_stride;
            for (var k = 0u; k < p.k_in; k++) {
                acc += x_normed(r, k, st) * load_w1(wrow + k);
            }
            acc += bq[p.b_off + h * p.d + c];
        }
        qs[qr * D4 + c / 4u][c % 4u] = acc;
    }
}
#endif

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let h = wid.y;
    let kvh = h / (p.heads / p.kv_heads);
    let r0 = wid.x * BQ;
    let lr = tid / LANES;
    let lane = tid % LANES;
    let row = r0 + lr;
    let live_row = row < p.sq;
    let r = min(row, p.sq - 1u);

    // This row's key range and the block's union (the loop bounds, the same for the workgroup).
    let span = key_span(r, wid.x, r0, BQ);
    let lo = span.x;
    let hi = span.y;
    let span_lo = span.z;
    let span_hi = span.w;

    // The block's q rows (clamped past sq: computed, never stored), then their norm / rotation.
#if QPROJ
    project_q(r0, h, tid);
#else
    for (var e = tid; e < BQ * DB; e += WG) {
        let qr = e / DB;
        let c = e % DB;
        let ok = c < p.d;
        let i = p.q_off + min(r0 + qr, p.sq - 1u) * p.q_stride + h * p.d + c;
        qs[qr * D4 + c / 4u][c % 4u] = select(0.0, q[select(0u, i, ok)], ok);
    }
#endif
    workgroupBarrier();
    prepare(0u, BQ, r0, p.sq - 1u, tid);

    var m = NEG;
    var l = 0.0;
    var acc: array<f32, DL>;
    let kb = p.k_off + kvh * p.d;
    let vb = p.v_off + kvh * p.d;
#if SPLIT
    // This workgroup's run of key tiles of the span.
    let tiles_all = (span_hi - min(span_lo, span_hi) + BK - 1u) / BK;
    let per = (tiles_all + SPLIT - 1u) / SPLIT;
    let run_lo = min(span_lo + wid.z * per * BK, span_hi);
    let run_hi = min(run_lo + per * BK, span_hi);
#else
    let run_lo = span_lo;
    let run_hi = span_hi;
#endif
    for (var base = run_lo; base < run_hi; base += BK) {
        let count = min(BK, run_hi - base);
        stage(0u, base, count, kb, p.k_stride, tid);
        stage(1u, base, count, vb, p.v_stride, tid);
        workgroupBarrier();
        prepare(1u, count, base, p.skv - 1u, tid);

        // Scores of this lane's keys of the tile.
        var mx = NEG;
        for (var t = lane; t < BK; t += LANES) {
            let j = base + t;
            var visible = t < count && j >= lo && j < hi;
            visible = visible && key_kept(j);
            var d4 = vec4<f32>(0.0);
            for (var c = 0u; c < D4; c++) {
                d4 += qs[lr * D4 + c] * ks[t * D4 + c];
            }
            let s = select(NEG, (d4.x + d4.y + d4.z + d4.w) * p.scale, visible);
            ps[lr * BK + t] = s;
            mx = max(mx, s);
        }
        let m_new = max(m, row_reduce(mx, tid, true));
        var sum = 0.0;
        for (var t = lane; t < BK; t += LANES) {
            let s = ps[lr * BK + t];
            let pt = select(0.0, exp(s - m_new), s > NEG);
            ps[lr * BK + t] = pt;
            sum += pt;
        }
        let alpha = exp(m - m_new);
        l = l * alpha + row_reduce(sum, tid, false);
        m = m_new;
        // row_reduce's barriers made every lane's probabilities visible.
        for (var c = 0u; c < DL; c++) {
            var a = acc[c] * alpha;
            let col = lane * DL + c;
            for (var t = 0u; t < BK; t++) {
                a += ps[lr * BK + t] * vs[t * D4 + col / 4u][col % 4u];
            }
            acc[c] = a;
        }
        workgroupBarrier();
    }
#if SPLIT
    if (live_row) {
        let pb = ((wid.z * p.sq + row) * p.heads + h) * (p.d + 2u);
        for (var c = 0u; c < DL; c++) {
            let col = lane * DL + c;
            if (col < p.d) {
                part[pb + col] = acc[c];
            }
        }
        if (lane == 0u) {
            part[pb + p.d] = m;
            part[pb + p.d + 1u] = l;
        }
    }
#else
    if (live_row) {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let ob = p.o_off + row * p.o_stride + h * p.d;
        for (var c = 0u; c < DL; c++) {
            let col = lane * DL + c;
            if (col < p.d) {
                o[ob + col] = acc[c] * inv;
            }
        }
    }
#endif
}
#endif
