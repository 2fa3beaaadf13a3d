// Weight reads in the storage dtype WDT (0 = f32, 1 = f16, 2 = bf16 packed in u32), always returned
// as f32. Declares the binding `w` at W_BINDING. Offsets are in elements; 8-element reads need an
// offset that is a multiple of 8, which the engine guarantees by padding weight rows.

#if WDT == 0
@group(0) @binding(W_BINDING) var<storage, read> w: array<vec4<f32>>;

fn load_w8(e: u32) -> mat2x4<f32> {
    let i = e / 4u;
    return mat2x4<f32>(w[i], w[i + 1u]);
}

fn load_w1(e: u32) -> f32 {
    return w[e / 4u][e % 4u];
}
#else
@group(0) @binding(W_BINDING) var<storage, read> w: array<vec4<u32>>;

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
#endif
