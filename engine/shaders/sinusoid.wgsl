// Sinusoidal features of scalar positions t[r] (timesteps, time buckets):
//   f_j = t · freq[j],  j < half   (freq_j = exp(−ln(base)·j / denom), tabulated on the host)
//   y[r] = [cos f, sin f]  (COS_FIRST = 1, diffusers flip_sin_to_cos)   or   [sin f, cos f]
// The frequencies are tabulated on the host with a correctly rounded exp, and the angle t·freq is
// an f32 product, as in the PyTorch references; the angle is then reduced to [−π, π] before sin/cos.
// Defines: WG, COS_FIRST.

#params

@group(0) @binding(1) var<storage, read> t: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> freq: array<f32>;

// f − k·2π in [−π, π] (Cody–Waite, 2π split in an exact head and a tail), so sin/cos stay accurate
// for angles of ~1000 rad on backends whose sin/cos are only specified on [−π, π].
fn reduce_angle(f: f32) -> f32 {
    let k = round(f * 0.15915494309189535);
    return (f - k * 6.28125) - k * 0.0019353071795864769;
}

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let r = gid.y;
    if (j >= p.half || r >= p.rows) {
        return;
    }
    let f = reduce_angle(t[p.t_off + r] * freq[p.f_off + j]);
    let yb = p.y_off + r * p.y_stride;
#if COS_FIRST
    y[yb + j] = cos(f);
    y[yb + p.half + j] = sin(f);
#else
    y[yb + j] = sin(f);
    y[yb + p.half + j] = cos(f);
#endif
}
