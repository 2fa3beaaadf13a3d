// y = act(x·Wᵀ + b) (or y += …) for hardware GPUs: workgroup tiles staged through workgroup memory,
// register tiles per invocation, and optionally cooperative matrices (tensor cores). Computes what
// gemm.wgsl computes (same Params, same BIAS / ACT / ACCUM epilogue, W in PyTorch (out, in)
// layout stored f32 / f16 / bf16 / int8 / int4), shaped for GPUs rather than for lavapipe.
//
// Why this shape:
// * A workgroup owns a BM × BN tile of y and walks K in steps of BK. Each step stages an x tile
//   (BM × BK) and a W tile (BN × BK) in workgroup memory, so every x and W element fetched from
//   global memory is reused BN resp. BM times from fast memory (gemm.wgsl re-reads W per ROWS rows
//   and x per invocation; on a GPU that is bandwidth-bound at ~20% of peak).
// * Global reads are coalesced: consecutive invocations read consecutive k of one row (x), and
//   consecutive 16-byte chunks of one W row. The tiles are stored k-major (element (k, m) at
//   k·XP + m), so the inner product reads a run of m (or n) values per k: contiguous,
//   conflict-free for W (each invocation a different vec4) and a broadcast for x (the invocations
//   of one row group read the same address). The PAD columns shift rows off the same banks for the
//   transposing writes, and keep every row start 16-byte aligned (cooperative loads need that).
// * W is unpacked from f16 / bf16 to f32 (or to f16 for the half paths) while staging, once per
//   element per workgroup, not once per multiply; quantized W likewise (int4 times its group's
//   scale; int8 as the integers, exact in f16, its row scales applied in the epilogue).
// * Double buffering: while the tile of step t is multiplied, the invocations already hold the
//   global values of step t + 1 in registers (`fetch`), and write them into the other buffer
//   afterwards (`commit`). One barrier per K step: the buffer written in step t was last read in
//   step t − 1, before the barrier that ended it.
// * Each invocation keeps TM × 4 accumulators (TM rows, one vec4 of columns) in a fixed-size
//   array; every loop over them has a compile-time trip count, so the compiler unrolls them and
//   the array lives in registers (no array indexed by a run-time value).
// * Edges: loads past M, N or K are zero-filled (x past K may hold anything, even NaN, and must
//   never be multiplied in; W is zero-padded to 8 columns but masked anyway, so a column slice of
//   a wider weight is also correct), and stores past M or N are skipped. The index of a masked
//   load is replaced before the read (x: by 0; W: by the batch's first element, whose int4 group
//   scale is also in bounds), so no read leaves the bound window even with unchecked shader
//   modules.
//
// The matrix step (defines HALF, TILE16, COOP, CM):
// * HALF = 0: the SIMT path. f32 operands, f32 tiles, FMAs into the register tile, the epilogue
//   straight from registers. BM = 128, BN = 64, BK = 16, TM = 8: 256 invocations, 32 outputs
//   each, 25 KiB of workgroup memory (fits the 32 KiB of lavapipe and Metal).
// * HALF = 1, COOP = 1: cooperative matrices. Operands are f16 (x rounded to f16 while staging, W
//   converted from its storage dtype: exact for f16, exact for bf16 inside f16's normal range),
//   f32 accumulation in CM × CM `coop_mat` tiles. Each subgroup owns a (2·CM) × (2·CM) block of the
//   tile (2 × 2 accumulators), stores them with `coopStore` into workgroup memory (cs), and the
//   epilogue reads cs: an epilogue cannot see a coop_mat's elements directly. The block a subgroup
//   owns comes from @builtin(subgroup_id): with the expected subgroup size (32: NVIDIA, Apple) the
//   four subgroups of a 128-invocation workgroup own one block each in one pass; with larger
//   subgroups the K walk is repeated in passes until every block was owned once, and surplus
//   subgroups of smaller sizes compute a clamped block and skip its store. Cooperative operations
//   must be in uniform control flow (naga rejects coopLoad / coopMultiplyAdd under a non-uniform
//   branch), so only the store is conditional, on a subgroup-uniform value.
// * HALF = 1, COOP = 0: the twin of the cooperative path. The same geometry, the same f16-rounded
//   operands in the same staged tiles (f16 arrays with TILE16 = 1, which needs SHADER_F16; f32
//   arrays holding f16-rounded values with TILE16 = 0, sharing their storage with cs), the same cs
//   and epilogue, with the matrix step done by SIMT FMAs. Adapters without cooperative matrices
//   (lavapipe, CI) thereby test everything of the cooperative path but its matrix instructions and
//   the block-to-subgroup assignment.
//
// GLU == 1 (gated linear unit, as in gemm.wgsl): W holds 2N rows, the gate's N then the up
// projection's N, b holds 2N values, and y[:, j] = act(x·W[j]ᵀ + b[j]) · (x·W[N + j]ᵀ + b[N + j]).
// The tile's BN columns then stand for BN / 2 outputs: each group of 4 tile columns holds the gate
// rows of 2 outputs, then their up rows, so one invocation's vec4 of accumulators (and one
// 4-column group of the C tile) holds both halves of its outputs and the matrix step is unchanged.
//
// NORM (and NAFFINE, NBIAS, NMOD, FLAG) fuses the norm before the layer as in gemm.wgsl: a
// prologue computes the BM rows' statistics (WG / BM invocations per row, two passes), and
// `fetch` normalizes each x value on its way into the tile. Batches (grid z) as in gemm.wgsl.
//
// * F16MUL = 1 (with HALF = 1, TILE16 = 1, COOP = 0): the f16-arithmetic SIMT path. The SIMT
//   geometry on f16 tiles (13 KiB of workgroup memory instead of 25), each k's 4 W values and
//   each x value multiplied as f16 (a vec4<f16> product: packed f16 multiplies where the GPU has
//   them), the products added into the f32 register tile, the epilogue from registers as for
//   HALF = 0 (no C tile: it would not fit 32 KiB beside the tiles).
//
// Defines: BM, BN, BK, TM (tile geometry), WDT (weight dtype), BIAS, ACT, ACCUM, GLU, NORM, NAFFINE,
// NBIAS, NMOD, FLAG,
// W_BINDING (= 2), HALF, TILE16, COOP, CM (cooperative matrix size, 16 or 8; 0 without COOP),
// F16MUL.

#if TILE16
enable f16;
#endif
#if COOP
enable wgpu_cooperative_matrix;
#endif

#include "common.wgsl"

#include "gemm_params.wgsl"
@group(0) @binding(1) var<storage, read> x: array<f32>;
#include "weights.wgsl"
#include "gemm_epilogue.wgsl"

// Columns per invocation (one vec4), invocations per workgroup, invocations across a tile row.
const TN: u32 = 4u;
const WG: u32 = (BM / TM) * (BN / TN);
const COLS: u32 = BN / TN;
// Output columns per workgroup.
#if GLU
const OUTN: u32 = BN / 2u;
#else
const OUTN: u32 = BN;
#endif

// Tile rows (one per k) are padded: 4 f32 keeps vec4 alignment for the SIMT path; 8 elements keep
// the 16-byte alignment that cooperative loads require of row starts and strides.
#if HALF
const PAD: u32 = 8u;
#else
const PAD: u32 = 4u;
#endif
const XP: u32 = BM + PAD;
const WP: u32 = BN + PAD;
const XT: u32 = BK * XP;
const WT: u32 = BK * WP;
// Two buffers of each: [x0][x1][w0][w1].
const TILES: u32 = 2u * (XT + WT);

// Staging work per invocation: LX x elements, LW W chunks of CW elements (weights.wgsl's `wchunk`:
// a vec4 of f32, a vec4 of u32 holding 8 packed 16-bit values, a u32 of 4 int8 or 8 int4 values).
const LX: u32 = BM * BK / WG;
const WCH: u32 = BN * BK / CW;
const LW: u32 = (WCH + WG - 1u) / WG;

fn xi(b: u32, k: u32, m: u32) -> u32 {
    return b * XT + k * XP + m;
}

fn wi(b: u32, k: u32, n: u32) -> u32 {
    return 2u * XT + b * WT + k * WP + n;
}

#if HALF == 0
var<workgroup> tiles: array<vec4<f32>, TILES / 4u>;

fn put(i: u32, v: f32) {
    tiles[i >> 2u][i & 3u] = v;
}

fn get1(i: u32) -> f32 {
    return tiles[i >> 2u][i & 3u];
}

// i is a multiple of 4 at every call.
fn get4(i: u32) -> vec4<f32> {
    return tiles[i >> 2u];
}
#else
// The C tile of the half paths, row-major with a stride of CP (16-byte aligned rows).
const CP: u32 = BN + 4u;
const CS: u32 = BM * CP;
#if TILE16
var<workgroup> tiles: array<f16, TILES>;
#if F16MUL == 0
var<workgroup> cs: array<f32, CS>;
#endif

fn put(i: u32, v: f32) {
    tiles[i] = f16(v);
}

fn get1(i: u32) -> f32 {
    return f32(tiles[i]);
}

#if F16MUL == 0
fn cs_put(i: u32, v: f32) {
    cs[i] = v;
}

fn cs_get(i: u32) -> f32 {
    return cs[i];
}
#endif

// Four staged f16 values from i (a multiple of 4) on, as f16.
fn get4h(i: u32) -> vec4<f16> {
    return vec4<f16>(tiles[i], tiles[i + 1u], tiles[i + 2u], tiles[i + 3u]);
}
#else
// Without f16 the staged values are f16-rounded f32, and the C tile reuses the tiles' storage:
// both are f32, the K walk is over (its last barrier passed) before C is written, and two separate
// arrays would pass lavapipe's 32 KiB.
var<workgroup> tiles: array<f32, max(TILES, CS)>;

// v rounded to the nearest f16 value (ties to even), as f32, in integer arithmetic:
// quantizeToF16 would need naga's SHADER_FLOAT16_IN_FLOAT32, which the engine does not require.
// Normal range: round the f32 mantissa to 10 bits (a carry rightly bumps the exponent); below
// 2^-14: to a multiple of 2^-24 (f16 subnormals; the scaling by 2^24 is exact); from 65520 up: inf.
fn round_f16(v: f32) -> f32 {
    let u = bitcast<u32>(v);
    if ((u & 0x7f800000u) == 0x7f800000u) {
        return v; // inf, NaN
    }
    let a = abs(v);
    var r = bitcast<f32>((u + 0xfffu + ((u >> 13u) & 1u)) & 0xffffe000u);
    r = select(r, round(v * 16777216.0) * 5.9604644775390625e-8, a < 6.103515625e-5);
    return select(r, bitcast<f32>((u & 0x80000000u) | 0x7f800000u), a >= 65520.0);
}

fn put(i: u32, v: f32) {
    tiles[i] = round_f16(v);
}

fn get1(i: u32) -> f32 {
    return tiles[i];
}

fn cs_put(i: u32, v: f32) {
    tiles[i] = v;
}

fn cs_get(i: u32) -> f32 {
    return tiles[i];
}
#endif

fn get4(i: u32) -> vec4<f32> {
    return vec4<f32>(get1(i), get1(i + 1u), get1(i + 2u), get1(i + 3u));
}
#endif

#if NORM
// (mean, inverse deviation) of the tile's rows, and the partial sums behind them.
var<workgroup> nstat: array<vec2<f32>, BM>;
var<workgroup> npart: array<f32, WG>;
const LANES: u32 = WG / BM;

// The sum over the LANES invocations of this invocation's row (uniform control flow: barriers).
fn row_total(v: f32, tid: u32) -> f32 {
    npart[tid] = v;
    workgroupBarrier();
    var t = 0.0;
    let first = (tid / LANES) * LANES;
    for (var i = 0u; i < LANES; i++) {
        t += npart[first + i];
    }
    workgroupBarrier();
    return t;
}

// The statistics of rows m0 .. m0 + BM (clamped to the last row), two-pass like the norm kernel.
fn tile_stats(m0: u32, tid: u32) {
    let lane = tid % LANES;
    let base = xo + min(m0 + tid / LANES, p.m - 1u) * p.x_stride;
    let n = f32(p.k);
    var mean = 0.0;
#if NORM == 1
    var s = 0.0;
    for (var c = lane; c < p.k; c += LANES) {
        s += x[base + c];
    }
    mean = row_total(s, tid) / n;
#endif
    var q = 0.0;
    for (var c = lane; c < p.k; c += LANES) {
        let d = x[base + c] - mean;
        q += d * d;
    }
    let sq = row_total(q, tid);
    if (lane == 0u) {
        nstat[tid / LANES] = vec2<f32>(mean, inverseSqrt(sq / n + p.eps));
        flag_squares(sq);
    }
    workgroupBarrier();
}
#endif

// Global values of the next K step, held in registers between `fetch` and `commit`; with int4
// weights also each chunk's group scale (a chunk of 8 lies in one group).
var<private> xr: array<f32, LX>;
var<private> wr: array<wchunk, LW>;
#if WDT == 4
var<private> wsc: array<f32, LW>;
#endif

// The W row behind tile column c of the workgroup whose first output column is n0, and whether
// that output exists.
fn w_row(n0: u32, c: u32) -> vec2<u32> {
#if GLU
    let out = n0 + 2u * (c / 4u) + c % 2u;
    return vec2<u32>(out + select(0u, p.n, c % 4u >= 2u), u32(out < p.n));
#else
    return vec2<u32>(n0 + c, u32(n0 + c < p.n));
#endif
}

// Read the x and W values of the K step starting at k0 into registers (zero where masked).
fn fetch(m0: u32, n0: u32, k0: u32, tid: u32) {
    for (var r = 0u; r < LX; r++) {
        let e = r * WG + tid;
        let m = m0 + e / BK;
        let k = k0 + e % BK;
        let ok = m < p.m && k < p.k;
        let v = x[select(0u, xo + m * p.x_stride + k, ok)];
#if NORM
        xr[r] = select(0.0, norm_value(v, m, k, nstat[e / BK]), ok);
#else
        xr[r] = select(0.0, v, ok);
#endif
    }
    for (var r = 0u; r < LW; r++) {
        let c = r * WG + tid;
        let n = w_row(n0, c / (BK / CW));
        let k = k0 + (c % (BK / CW)) * CW;
        // k < p.k with k a multiple of CW (≤ 8) keeps the chunk inside the 8-padded row.
        let ok = c < WCH && n.y != 0u && k < p.k;
        let e = select(wo, wo + n.x * p.w_stride + k, ok);
        wr[r] = select(wchunk(), w[e / CW], ok);
#if WDT == 4
        wsc[r] = w_group_scale(e);
#endif
    }
}

// Write the registers of `fetch` into buffer b, transposed to k-major, converting W to f32 and
// masking W past K.
fn commit(b: u32, k0: u32, tid: u32) {
    for (var r = 0u; r < LX; r++) {
        let e = r * WG + tid;
        put(xi(b, e % BK, e / BK), xr[r]);
    }
    for (var r = 0u; r < LW; r++) {
        let c = r * WG + tid;
        if (c < WCH) {
            let n = c / (BK / CW);
            let kc = (c % (BK / CW)) * CW;
#if WDT == 4
            let sc = wsc[r];
#else
            let sc = 1.0;
#endif
            for (var i = 0u; i < CW; i++) {
                put(wi(b, kc + i, n), select(0.0, chunk_val(wr[r], i) * sc, k0 + kc + i < p.k));
            }
        }
    }
}

#if HALF && F16MUL == 0
// The epilogue of the half paths: the whole C tile from cs, consecutive invocations on
// consecutive columns (coalesced stores, conflict-free reads).
fn epilogue_cs(m0: u32, n0: u32, tid: u32) {
    for (var r = 0u; r < BM * OUTN / WG; r++) {
        let e = r * WG + tid;
        let i = e / OUTN;
        let j = e % OUTN;
#if GLU
        let c = 4u * (j / 2u) + j % 2u;
        store(m0 + i, n0 + j, cs_get(i * CP + c), cs_get(i * CP + c + 2u));
#else
        store(m0 + i, n0 + j, cs_get(i * CP + j), 0.0);
#endif
    }
}
#endif

#if COOP == 0
// One staged K step into the register tile: per k, one vec4 of W (this invocation's 4 columns) and
// TM x values (its rows).
fn simt_step(acc: ptr<function, array<vec4<f32>, TM>>, b: u32, tx: u32, ty: u32) {
    for (var kk = 0u; kk < BK; kk++) {
#if F16MUL
        // Products in f16, sums in f32.
        let bh = get4h(wi(b, kk, tx * TN));
        for (var i = 0u; i < TM; i++) {
            (*acc)[i] += vec4<f32>(tiles[xi(b, kk, ty * TM + i)] * bh);
        }
#else
        let bv = get4(wi(b, kk, tx * TN));
#endif
#if F16MUL
#elif HALF == 0
        for (var q = 0u; q < TM / 4u; q++) {
            let a = get4(xi(b, kk, ty * TM + 4u * q));
            (*acc)[4u * q] += a.x * bv;
            (*acc)[4u * q + 1u] += a.y * bv;
            (*acc)[4u * q + 2u] += a.z * bv;
            (*acc)[4u * q + 3u] += a.w * bv;
        }
#else
        for (var i = 0u; i < TM; i++) {
            (*acc)[i] += get1(xi(b, kk, ty * TM + i)) * bv;
        }
#endif
    }
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) tid: u32) {
    let n0 = wid.x * OUTN;
    let m0 = wid.y * BM;
    set_batch(wid.z);
#if NORM
    tile_stats(m0, tid);
#endif
    let steps = (p.k + BK - 1u) / BK;
    let tx = tid % COLS;
    let ty = tid / COLS;
    var acc: array<vec4<f32>, TM>;
    fetch(m0, n0, 0u, tid);
    commit(0u, 0u, tid);
    workgroupBarrier();
    for (var t = 0u; t < steps; t++) {
        let cur = t & 1u;
        let more = t + 1u < steps;
        if (more) {
            fetch(m0, n0, (t + 1u) * BK, tid);
        }
        simt_step(&acc, cur, tx, ty);
        if (more) {
            commit(cur ^ 1u, (t + 1u) * BK, tid);
        }
        workgroupBarrier();
    }
#if HALF == 0 || F16MUL
    for (var i = 0u; i < TM; i++) {
#if GLU
        for (var j = 0u; j < 2u; j++) {
            store(m0 + ty * TM + i, n0 + tx * 2u + j, acc[i][j], acc[i][j + 2u]);
        }
#else
        for (var j = 0u; j < TN; j++) {
            store(m0 + ty * TM + i, n0 + tx * TN + j, acc[i][j], 0.0);
        }
#endif
    }
#else
    // The route the cooperative path takes: C through workgroup memory, then the shared epilogue.
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < TN; j++) {
            cs_put((ty * TM + i) * CP + tx * TN + j, acc[i][j]);
        }
    }
    workgroupBarrier();
    epilogue_cs(m0, n0, tid);
#endif
}
#else
#if CM == 16
alias mat_a = coop_mat16x16<f16, A>;
alias mat_b = coop_mat16x16<f16, B>;
alias mat_c = coop_mat16x16<f32, C>;
#else
alias mat_a = coop_mat8x8<f16, A>;
alias mat_b = coop_mat8x8<f16, B>;
alias mat_c = coop_mat8x8<f32, C>;
#endif

// Subgroup blocks of (2·CM) × (2·CM): BCOLS across the tile, NBLK in all.
const BCOLS: u32 = BN / (2u * CM);
const NBLK: u32 = (BM / (2u * CM)) * BCOLS;
const CMS: u32 = CM;
// Zeros for the accumulators' initial value (a load is the one way to fill a coop_mat that every
// backend writes the same way).
var<workgroup> zc: array<f32, CM * CM>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) tid: u32,
        @builtin(subgroup_id) sg: u32, @builtin(num_subgroups) nsg: u32) {
    let n0 = wid.x * OUTN;
    let m0 = wid.y * BM;
    set_batch(wid.z);
#if NORM
    tile_stats(m0, tid);
#endif
    let steps = (p.k + BK - 1u) / BK;
    for (var i = tid; i < CM * CM; i += WG) {
        zc[i] = 0.0;
    }
    let sweeps = (NBLK + nsg - 1u) / nsg;
    for (var sweep = 0u; sweep < sweeps; sweep++) {
        let owned = sweep * nsg + sg;
        let blk = min(owned, NBLK - 1u);
        let bm = (blk / BCOLS) * (2u * CM);
        let bn = (blk % BCOLS) * (2u * CM);
        fetch(m0, n0, 0u, tid);
        commit(0u, 0u, tid);
        workgroupBarrier();
        var c00 = coopLoadT<mat_c>(&zc[0], CMS);
        var c01 = c00;
        var c10 = c00;
        var c11 = c00;
        for (var t = 0u; t < steps; t++) {
            let cur = t & 1u;
            let more = t + 1u < steps;
            if (more) {
                fetch(m0, n0, (t + 1u) * BK, tid);
            }
            // A (x) is column-major in the k-major tile, B (Wᵀ: B[k][n] = W[n][k]) row-major.
            for (var kk = 0u; kk < BK; kk += CM) {
                let a0 = coopLoad<mat_a>(&tiles[xi(cur, kk, bm)], XP);
                let a1 = coopLoad<mat_a>(&tiles[xi(cur, kk, bm + CM)], XP);
                let b0 = coopLoadT<mat_b>(&tiles[wi(cur, kk, bn)], WP);
                let b1 = coopLoadT<mat_b>(&tiles[wi(cur, kk, bn + CM)], WP);
                c00 = coopMultiplyAdd(a0, b0, c00);
                c01 = coopMultiplyAdd(a0, b1, c01);
                c10 = coopMultiplyAdd(a1, b0, c10);
                c11 = coopMultiplyAdd(a1, b1, c11);
            }
            if (more) {
                commit(cur ^ 1u, (t + 1u) * BK, tid);
            }
            workgroupBarrier();
        }
        // Subgroup-uniform: surplus subgroups computed a clamped copy of a block and store nothing.
        if (owned < NBLK) {
            coopStoreT(c00, &cs[bm * CP + bn], CP);
            coopStoreT(c01, &cs[bm * CP + bn + CM], CP);
            coopStoreT(c10, &cs[(bm + CM) * CP + bn], CP);
            coopStoreT(c11, &cs[(bm + CM) * CP + bn + CM], CP);
        }
    }
    workgroupBarrier();
    epilogue_cs(m0, n0, tid);
}
#endif
