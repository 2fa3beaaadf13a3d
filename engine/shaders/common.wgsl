// Shared helpers: activations. Included by other kernels.

const SQRT_2_OVER_PI: f32 = 0.7978845608028654;
const INV_SQRT_2: f32 = 0.7071067811865476;

// erf with |error| < 1.2e-7 everywhere (Numerical Recipes erfc, Chebyshev fit), so GELU-erf stays
// at f32 accuracy on every backend (WGSL has no erf builtin).
fn erf_f32(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277)))))))));
    return select(r - 1.0, 1.0 - r, x >= 0.0);
}

// tanh clamped so no backend overflows exp() inside it (|x| > 10 is ±1 in f32 anyway).
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -10.0, 10.0));
}

fn gelu_tanh(x: f32) -> f32 {
    return 0.5 * x * (1.0 + tanh_safe(SQRT_2_OVER_PI * (x + 0.044715 * x * x * x)));
}

fn gelu_erf(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_f32(x * INV_SQRT_2));
}

fn silu(x: f32) -> f32 {
    return x / (1.0 + exp(-x));
}

// ACT: 0 none, 1 GELU-tanh, 2 GELU-erf, 3 SiLU, 4 ReLU.
fn activate(x: f32) -> f32 {
#if ACT == 1
    return gelu_tanh(x);
#elif ACT == 2
    return gelu_erf(x);
#elif ACT == 3
    return silu(x);
#elif ACT == 4
    return max(x, 0.0);
#else
    return x;
#endif
}

// The derivative of `activate` at x (the backward pass multiplies the upstream gradient by it).
// ReLU's is 0 at 0, as PyTorch's.
fn activate_grad(x: f32) -> f32 {
#if ACT == 1
    let c = SQRT_2_OVER_PI * (1.0 + 3.0 * 0.044715 * x * x);
    let t = tanh_safe(SQRT_2_OVER_PI * (x + 0.044715 * x * x * x));
    return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c;
#elif ACT == 2
    return 0.5 * (1.0 + erf_f32(x * INV_SQRT_2)) + x * exp(-0.5 * x * x) * (INV_SQRT_2 * 0.5641895835477563);
#elif ACT == 3
    let s = 1.0 / (1.0 + exp(-x));
    return s * (1.0 + x * (1.0 - s));
#elif ACT == 4
    return select(0.0, 1.0, x > 0.0);
#else
    return 1.0;
#endif
}
