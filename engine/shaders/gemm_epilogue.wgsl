// What both GEMM kernels share after their x and W bindings: y and the bias, the fused norm
// (NORM: 1 LayerNorm, 2 RMSNorm; NAFFINE, NBIAS, NMOD; FLAG) with one x value through it given its
// row's statistics (mean, inverse deviation), and the epilogue of one output element (bias,
// activation, GLU, ACCUM, the EULER second output). Included after gemm_params.wgsl; each kernel
// computes the statistics of its rows in its own prologue.

@group(0) @binding(3) var<storage, read_write> y: array<f32>;
#if BIAS
@group(0) @binding(4) var<storage, read> bias: array<f32>;
#endif
#if NAFFINE
@group(0) @binding(5) var<storage, read> nw: array<f32>;
#endif
#if NBIAS
@group(0) @binding(6) var<storage, read> nb: array<f32>;
#endif
#if NMOD
@group(0) @binding(7) var<storage, read> md: array<f32>;
#endif
#if FLAG
@group(0) @binding(8) var<storage, read_write> flags: array<atomic<u32>>;
#endif

#if EULER
@group(0) @binding(9) var<storage, read_write> ex: array<f32>;
#endif

// The EULER epilogue's second output for element (row, col) of value v.
fn euler_step(row: u32, col: u32, v: f32) {
#if EULER
    let i = p.e_off + row * p.e_stride + col;
    ex[i] += p.e_scale * v;
#endif
}

fn norm_value(x: f32, row: u32, k: u32, st: vec2<f32>) -> f32 {
#if NORM
    var v = (x - st.x) * st.y;
#if NAFFINE
    v *= nw[nwo + k];
#endif
#if NBIAS
    v += nb[nbo + k];
#endif
#if NMOD
    let mrow = select(0u, (row / max(p.mod_group, 1u)) * p.mod_stride, p.mod_stride != 0u);
    v = v * (1.0 + md[p.scale_off + mrow + k]) + md[p.shift_off + mrow + k];
#endif
    return v;
#else
    return x;
#endif
}

// Raise the flag when a row's sum of squares is not finite (by the bits: an all-ones exponent is
// an infinity or a NaN).
fn flag_squares(sq: f32) {
#if FLAG
    if ((bitcast<u32>(sq) & 0x7f800000u) == 0x7f800000u) {
        atomicOr(&flags[p.flag_slot], 0x3f800000u);
    }
#endif
}

fn biased(acc: f32, col: u32) -> f32 {
#if BIAS
    return acc + bias[bo + col];
#else
    return acc;
#endif
}

// The epilogue of one output element; `up` is the up projection's sum (GLU), else unused.
fn store(row: u32, col: u32, acc: f32, up: f32) {
    if (row >= p.m || col >= p.n) {
        return;
    }
#if WDT == 3
    // int8: the row scales, which commute with the dot product (weights.wgsl).
    var v = activate(biased(acc * w_row_scale(col), col));
#if GLU
    v *= biased(up * w_row_scale(p.n + col), p.n + col);
#endif
#else
    var v = activate(biased(acc, col));
#if GLU
    v *= biased(up, p.n + col);
#endif
#endif
    let i = yo + row * p.y_stride + col;
#if ACCUM
    y[i] += v;
#else
    y[i] = v;
#endif
    euler_step(row, col, v);
}
