// Weight reads in the storage dtype WDT (0 = f32, 1 = f16, 2 = bf16 packed in u32, 3 = int8,
// 4 = int4), always returned as f32. Declares the binding `w` at W_BINDING, an array of `wchunk`:
// CW elements per array element (a staging unit of gemm_tiled.wgsl). Offsets are in elements;
// 8-element reads need an offset that is a multiple of 8, which the engine guarantees by padding
// weight rows.
//
// The quantized formats (engine/src/quant.rs; GEMM kernels only: they need the GEMM parameter
// block for their scales, bound at binding 10):
// * int8: a byte per value, signed. The scale is one per output row, so it commutes with the dot
//   product: `load_w8` returns the integers and the epilogue multiplies each sum by its row's
//   scale (`w_row_scale`), once per output rather than once per multiply.
// * int4: a nibble per value, offset by 8, 8 values per u32 (the first in the lowest bits); one
//   scale per group of 2^g_shift values of a row. A row is a whole number of groups, so the group
//   of element e (counted from the view's first element) is (e − w_off) >> g_shift, and its scale
//   is at s_off + that: `load_w8` returns the integers times their group's scale.

#if WDT == 0
alias wchunk = vec4<f32>;
const CW: u32 = 4u;
#elif WDT == 1 || WDT == 2
alias wchunk = vec4<u32>;
const CW: u32 = 8u;
#elif WDT == 3
alias wchunk = u32;
const CW: u32 = 4u;
#else
alias wchunk = u32;
const CW: u32 = 8u;
#endif
@group(0) @binding(W_BINDING) var<storage, read> w: array<wchunk>;

#if WDT == 3 || WDT == 4
@group(0) @binding(10) var<storage, read> w_scales: array<f32>;

// Value i (0..4) of a word of four int8 values: its byte, sign-extended.
fn int8_at(q: u32, i: u32) -> f32 {
    return f32(bitcast<i32>(q << (24u - 8u * i)) >> 24u);
}

// Value i (0..8) of a word of eight int4 values, as the signed integer.
fn int4_at(q: u32, i: u32) -> f32 {
    return f32((q >> (4u * i)) & 15u) - 8.0;
}

fn int4_word(q: u32) -> mat2x4<f32> {
    let lo = vec4<f32>(f32(q & 15u), f32((q >> 4u) & 15u), f32((q >> 8u) & 15u), f32((q >> 12u) & 15u));
    let hi = vec4<f32>(f32((q >> 16u) & 15u), f32((q >> 20u) & 15u), f32((q >> 24u) & 15u), f32(q >> 28u));
    return mat2x4<f32>(lo - 8.0, hi - 8.0);
}

// The scale of int4 element e's group (1 for int8: its scale joins in the epilogue).
fn w_group_scale(e: u32) -> f32 {
#if WDT == 4
    return w_scales[p.s_off + ((e - p.w_off) >> p.g_shift)];
#else
    return 1.0;
#endif
}

// The int8 scale of W row `row` of this batch (1 for int4, whose scales are in its values).
fn w_row_scale(row: u32) -> f32 {
#if WDT == 3
    return w_scales[so + row];
#else
    return 1.0;
#endif
}

// The staged value i of a chunk, without its scale.
fn chunk_val(q: wchunk, i: u32) -> f32 {
#if WDT == 3
    return int8_at(q, i);
#else
    return int4_at(q, i);
#endif
}

fn load_w8(e: u32) -> mat2x4<f32> {
#if WDT == 3
    let a = w[e / 4u];
    let b = w[e / 4u + 1u];
    return mat2x4<f32>(vec4<f32>(int8_at(a, 0u), int8_at(a, 1u), int8_at(a, 2u), int8_at(a, 3u)),
                       vec4<f32>(int8_at(b, 0u), int8_at(b, 1u), int8_at(b, 2u), int8_at(b, 3u)));
#else
    return int4_word(w[e / 8u]) * w_group_scale(e);
#endif
}
#elif WDT == 0
fn chunk_val(q: wchunk, i: u32) -> f32 {
    return q[i];
}

fn load_w8(e: u32) -> mat2x4<f32> {
    let i = e / 4u;
    return mat2x4<f32>(w[i], w[i + 1u]);
}

fn load_w1(e: u32) -> f32 {
    return w[e / 4u][e % 4u];
}
#else
// IEEE half to f32 in integer arithmetic: exact for every value (subnormals, ±inf, NaN), and it
// needs no capability (unpack2x16float needs naga's SHADER_FLOAT16_IN_FLOAT32, which not every
// downlevel backend has).
fn half_to_f32(h: u32) -> f32 {
    let em = h & 0x7fffu;
    var v = bitcast<f32>((em << 13u) + 0x38000000u);            // normal: rebias the exponent
    v = select(v, f32(em) * 5.9604644775390625e-8, em < 0x400u);  // subnormal: m · 2^-24
    v = select(v, bitcast<f32>((em << 13u) + 0x70000000u), em >= 0x7c00u); // inf / NaN
    return bitcast<f32>(bitcast<u32>(v) | ((h & 0x8000u) << 16u));
}

// Two 16-bit values packed in one u32, the lower half first. WDT: 1 = f16, 2 = bf16.
fn unpack2(u: u32) -> vec2<f32> {
#if WDT == 1
    return vec2<f32>(half_to_f32(u & 0xffffu), half_to_f32(u >> 16u));
#else
    return vec2<f32>(bitcast<f32>(u << 16u), bitcast<f32>(u & 0xffff0000u));
#endif
}

fn load_w8(e: u32) -> mat2x4<f32> {
    let q = w[e / 8u];
    return mat2x4<f32>(vec4<f32>(unpack2(q.x), unpack2(q.y)), vec4<f32>(unpack2(q.z), unpack2(q.w)));
}

fn load_w1(e: u32) -> f32 {
    let word = w[e / 8u][(e / 2u) % 4u];
    return unpack2(word)[e % 2u];
}

fn chunk_val(q: wchunk, i: u32) -> f32 {
    return unpack2(q[i / 2u])[i % 2u];
}
#endif
