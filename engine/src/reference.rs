//! Plain CPU references in f64, the independent check every kernel is tested against (and what
//! `worldtokens` self-checks can compare an adapter with). Row-major slices, rows × cols.

use crate::kernels::Activation;

/// erf to ~1e-16 (series for small |x|, continued fraction for the tail).
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    let r = if a < 2.5 {
        // Maclaurin series: erf(x) = 2/√π Σ (−1)ⁿ x^(2n+1) / (n! (2n+1))
        let mut term = a;
        let mut sum = a;
        for n in 1..200 {
            let n = n as f64;
            term *= -a * a / n;
            let add = term / (2.0 * n + 1.0);
            sum += add;
            if add.abs() <= 1e-17 * sum.abs() {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction (Lentz), converges quickly for a >= 2.5.
        let tiny = 1e-300;
        let mut f = a;
        let mut c = a;
        let mut d = 0.0;
        for k in 1..200 {
            let an = k as f64 / 2.0;
            d = a + an * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = a + an / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (-a * a).exp() / (f * std::f64::consts::PI.sqrt())
    };
    if x < 0.0 {
        -r
    } else {
        r
    }
}

impl Activation {
    /// The activation in f64, for CPU references (the kernels evaluate it in f32).
    pub fn apply(self, x: f64) -> f64 {
        match self {
            Activation::None => x,
            Activation::GeluTanh => {
                0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
            }
            Activation::GeluErf => 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)),
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::Relu => x.max(0.0),
        }
    }
}

impl Activation {
    /// The activation's derivative in f64 (ReLU's is 0 at 0, as PyTorch's).
    pub fn derivative(self, x: f64) -> f64 {
        match self {
            Activation::None => 1.0,
            Activation::GeluTanh => {
                let c = (2.0 / std::f64::consts::PI).sqrt();
                let t = (c * (x + 0.044715 * x * x * x)).tanh();
                0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x)
            }
            Activation::GeluErf => {
                0.5 * (1.0 + erf(x / std::f64::consts::SQRT_2))
                    + x * (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
            }
            Activation::Silu => {
                let s = 1.0 / (1.0 + (-x).exp());
                s * (1.0 + x * (1.0 - s))
            }
            Activation::Relu => f64::from(u8::from(x > 0.0)),
        }
    }
}

/// The gradient of a LayerNorm's input from its output's `dy`: y = n·(1 + scale)·w + shift with
/// n = (x − mean)/√(var + eps) over rows of `cols`; `scale` one row shared by all rows, `w` the
/// affine weight (the bias and the shift do not reach x).
pub fn layer_norm_grad(
    x: &[f32],
    dy: &[f32],
    cols: usize,
    eps: f32,
    w: Option<&[f32]>,
    scale: Option<&[f32]>,
) -> Vec<f64> {
    let rows = x.len() / cols;
    let mut dx = vec![0.0; x.len()];
    for r in 0..rows {
        let row = &x[r * cols..(r + 1) * cols];
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        let n: Vec<f64> = row.iter().map(|&v| (v as f64 - mean) * inv).collect();
        let g: Vec<f64> = (0..cols)
            .map(|c| {
                dy[r * cols + c] as f64 * scale.map_or(1.0, |s| 1.0 + s[c] as f64) * w.map_or(1.0, |w| w[c] as f64)
            })
            .collect();
        let g_mean = g.iter().sum::<f64>() / cols as f64;
        let gn_mean = g.iter().zip(&n).map(|(a, b)| a * b).sum::<f64>() / cols as f64;
        for c in 0..cols {
            dx[r * cols + c] = inv * (g[c] - g_mean - n[c] * gn_mean);
        }
    }
    dx
}

/// The gradients (dq, dk, dv) of [`attention`] from its output's `dout` (sq, h·d): dk and dv
/// (skv, hkv·d) summed over the query heads that share a K/V head.
#[allow(clippy::too_many_arguments)]
pub fn attention_grad(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dout: &[f32],
    sq: usize,
    skv: usize,
    heads: usize,
    kv_heads: usize,
    d: usize,
    scale: f32,
    visible: impl Fn(usize, usize) -> bool,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut dq, mut dk, mut dv) =
        (vec![0.0; sq * heads * d], vec![0.0; skv * kv_heads * d], vec![0.0; skv * kv_heads * d]);
    let group = heads / kv_heads;
    let (qi, ki) = (
        |i: usize, h: usize, c: usize| i * heads * d + h * d + c,
        |j: usize, h: usize, c: usize| j * kv_heads * d + h * d + c,
    );
    for h in 0..heads {
        let kh = h / group;
        for i in 0..sq {
            let keys: Vec<usize> = (0..skv).filter(|&j| visible(i, j)).collect();
            if keys.is_empty() {
                continue;
            }
            let s: Vec<f64> = keys
                .iter()
                .map(|&j| (0..d).map(|c| q[qi(i, h, c)] as f64 * k[ki(j, kh, c)] as f64).sum::<f64>() * scale as f64)
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            let p: Vec<f64> = e.iter().map(|x| x / z).collect();
            let dp: Vec<f64> = keys
                .iter()
                .map(|&j| (0..d).map(|c| dout[qi(i, h, c)] as f64 * v[ki(j, kh, c)] as f64).sum::<f64>())
                .collect();
            let delta: f64 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
            for (t, &j) in keys.iter().enumerate() {
                let ds = p[t] * (dp[t] - delta);
                for c in 0..d {
                    dq[qi(i, h, c)] += ds * k[ki(j, kh, c)] as f64 * scale as f64;
                    dk[ki(j, kh, c)] += ds * q[qi(i, h, c)] as f64 * scale as f64;
                    dv[ki(j, kh, c)] += p[t] * dout[qi(i, h, c)] as f64;
                }
            }
        }
    }
    (dq, dk, dv)
}

/// `act(x·Wᵀ + b)`: x (m, k), w (n, k).
pub fn linear(x: &[f32], w: &[f32], b: Option<&[f32]>, m: usize, k: usize, n: usize, act: Activation) -> Vec<f64> {
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut s = b.map_or(0.0, |b| b[c] as f64);
            for i in 0..k {
                s += x[r * k + i] as f64 * w[c * k + i] as f64;
            }
            y[r * n + c] = act.apply(s);
        }
    }
    y
}

/// LayerNorm (`rms = false`) or RMSNorm over rows of `cols`, with optional weight and bias and an
/// optional per-row-group modulation (scale, shift) of `groups` rows.
#[allow(clippy::too_many_arguments)]
pub fn norm(
    x: &[f32],
    cols: usize,
    rms: bool,
    eps: f32,
    w: Option<&[f32]>,
    b: Option<&[f32]>,
    modulation: Option<(&[f32], &[f32], usize)>,
) -> Vec<f64> {
    let rows = x.len() / cols;
    let mut y = vec![0.0; x.len()];
    for r in 0..rows {
        let row = &x[r * cols..(r + 1) * cols];
        let mean = if rms { 0.0 } else { row.iter().map(|&v| v as f64).sum::<f64>() / cols as f64 };
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for c in 0..cols {
            let mut v = (row[c] as f64 - mean) * inv;
            if let Some(w) = w {
                v *= w[c] as f64;
            }
            if let Some(b) = b {
                v += b[c] as f64;
            }
            if let Some((scale, shift, groups)) = modulation {
                let g = if groups == 1 { 0 } else { r / (rows / groups) };
                v = v * (1.0 + scale[g * cols + c] as f64) + shift[g * cols + c] as f64;
            }
            y[r * cols + c] = v;
        }
    }
    y
}

/// Rotate-half RoPE of x (rows, heads·d) with per-row angle tables cos/sin (rows, d/2).
pub fn rope(x: &[f32], rows: usize, heads: usize, d: usize, cos: &[f32], sin: &[f32]) -> Vec<f64> {
    let half = d / 2;
    let mut y: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    for r in 0..rows {
        for h in 0..heads {
            for i in 0..half {
                let base = r * heads * d + h * d + i;
                let (a, b) = (x[base] as f64, x[base + half] as f64);
                let (c, s) = (cos[r * half + i] as f64, sin[r * half + i] as f64);
                y[base] = a * c - b * s;
                y[base + half] = b * c + a * s;
            }
        }
    }
    y
}

/// softmax(q·kᵀ·scale)·v per head with `visible(query, key)` deciding the mask. q (sq, h·d),
/// k and v (skv, hkv·d). Rows with no visible key are zero.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    sq: usize,
    skv: usize,
    heads: usize,
    kv_heads: usize,
    d: usize,
    scale: f32,
    visible: impl Fn(usize, usize) -> bool,
) -> Vec<f64> {
    let mut o = vec![0.0; sq * heads * d];
    let group = heads / kv_heads;
    for h in 0..heads {
        let kh = h / group;
        for i in 0..sq {
            let keys: Vec<usize> = (0..skv).filter(|&j| visible(i, j)).collect();
            if keys.is_empty() {
                continue;
            }
            let s: Vec<f64> = keys
                .iter()
                .map(|&j| {
                    (0..d)
                        .map(|c| q[i * heads * d + h * d + c] as f64 * k[j * kv_heads * d + kh * d + c] as f64)
                        .sum::<f64>()
                        * scale as f64
                })
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for c in 0..d {
                o[i * heads * d + h * d + c] =
                    keys.iter().zip(&e).map(|(&j, p)| p * v[j * kv_heads * d + kh * d + c] as f64).sum::<f64>() / z;
            }
        }
    }
    o
}

/// Sinusoidal features, formed like the PyTorch references: the angle is the f32 product of the
/// position and the f32 frequency table; sin/cos in f64 of that angle.
pub fn sinusoid(t: &[f32], freq: &[f32], cos_first: bool) -> Vec<f64> {
    let half = freq.len();
    let mut y = vec![0.0; t.len() * 2 * half];
    for (r, &tr) in t.iter().enumerate() {
        for (j, &fj) in freq.iter().enumerate() {
            let f = (tr * fj) as f64;
            let (a, b) = if cos_first { (f.cos(), f.sin()) } else { (f.sin(), f.cos()) };
            y[r * 2 * half + j] = a;
            y[r * 2 * half + half + j] = b;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    #[test]
    fn erf_matches_known_values() {
        for (x, e) in [
            (0.0, 0.0),
            (0.5, 0.5204998778130465),
            (1.0, 0.8427007929497149),
            (2.0, 0.9953222650189527),
            (3.0, 0.9999779095030014),
            (-1.5, -0.9661051464753108),
        ] {
            assert!((super::erf(x) - e).abs() < 1e-14, "erf({x}) = {} vs {e}", super::erf(x));
        }
    }
}
