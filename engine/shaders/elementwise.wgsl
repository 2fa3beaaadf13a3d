// Element-wise operations on 2-D strided views (rows × cols, each operand with its own offset and
// row stride), so slices of fused tensors need no copies. OP:
//   0 COPY    y = a
//   1 ADD     y = a + b
//   2 AXPY    y = y + alpha·a      (residual add with alpha = 1; the Euler step x += dt·v)
//   3 SCALE   y = alpha·a
//   4 SWIGLU  y = silu(a) · b      (a = gate, b = up)
//   5 ACT     y = activate(a)      (ACT selects the function)
//   6 MUL     y = a · b
//   7 ACT_GRAD y = b · activate'(a)   (a = the activation's input, b = the gradient of its output)
// Defines: WG, OP, ACT.

#include "common.wgsl"

#params

@group(0) @binding(1) var<storage, read> a: array<f32>;
#if OP == 1 || OP == 4 || OP == 6 || OP == 7
@group(0) @binding(2) var<storage, read> b: array<f32>;
#endif
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let r = gid.y + gid.z * 65535u;
    if (c >= p.cols || r >= p.rows) {
        return;
    }
    let av = a[p.a_off + r * p.a_stride + c];
    let yi = p.y_off + r * p.y_stride + c;
#if OP == 1 || OP == 4 || OP == 6 || OP == 7
    let bv = b[p.b_off + r * p.b_stride + c];
#endif
#if OP == 0
    y[yi] = av;
#elif OP == 1
    y[yi] = av + bv;
#elif OP == 2
    y[yi] = y[yi] + p.alpha * av;
#elif OP == 3
    y[yi] = p.alpha * av;
#elif OP == 4
    y[yi] = silu(av) * bv;
#elif OP == 5
    y[yi] = activate(av);
#elif OP == 6
    y[yi] = av * bv;
#else
    y[yi] = bv * activate_grad(av);
#endif
}
