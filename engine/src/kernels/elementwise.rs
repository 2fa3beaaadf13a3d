//! Element-wise kernels over 2-D strided views.

use super::support::{check, f32_only, params, rows_grid, u32_of, Activation};
use crate::error::Result;
use crate::graph::Recorder;
use crate::shader::{Kernel, KernelKey};
use crate::tensor::Tensor;
use crate::tuning::{Caps, Tuning};

const WG: u32 = 64;

params! {
    struct Params {
        rows: u32,
        cols: u32,
        a_off: u32,
        a_stride: u32,
        b_off: u32,
        b_stride: u32,
        y_off: u32,
        y_stride: u32,
        alpha: f32,
        pad0: u32,
        pad1: u32,
        pad2: u32,
    }
}

/// The element-wise kernel.
pub(crate) const KERNEL: Kernel =
    Kernel { file: "elementwise.wgsl", params: Params::LAYOUT, inline_params: false, specializations: keys };

#[derive(Clone, Copy, PartialEq, Eq)]
enum Op {
    Copy = 0,
    Add = 1,
    Axpy = 2,
    Scale = 3,
    SwiGlu = 4,
    Act = 5,
    Mul = 6,
    ActGrad = 7,
}

fn key(op: Op, act: Activation) -> KernelKey {
    let act = if op == Op::Act || op == Op::ActGrad { act.id() } else { 0 };
    KernelKey::new(&KERNEL, &[("WG", WG), ("OP", op as u32), ("ACT", act)])
}

pub(crate) fn keys(_: &Tuning, _: &Caps) -> Vec<KernelKey> {
    let mut v: Vec<KernelKey> = [Op::Copy, Op::Add, Op::Axpy, Op::Scale, Op::SwiGlu, Op::Mul]
        .iter()
        .map(|&o| key(o, Activation::None))
        .collect();
    v.extend(Activation::ALL.iter().map(|&a| key(Op::Act, a)));
    v.extend(Activation::ALL.iter().map(|&a| key(Op::ActGrad, a)));
    v
}

fn record(
    rec: &mut Recorder,
    op: Op,
    act: Activation,
    alpha: f32,
    a: &Tensor,
    b: Option<&Tensor>,
    y: &Tensor,
) -> Result<()> {
    f32_only(&[(a, "input"), (y, "output")], "element-wise")?;
    let (rows, cols) = (y.rows(), y.cols());
    let same = |t: &Tensor| t.rows() == rows && t.cols() == cols;
    check(same(a), || {
        format!("element-wise: `{}` is {:?} but output `{}` is {:?}", a.name(), a.shape(), y.name(), y.shape())
    })?;
    let (av, yv) = (rec.view(a)?, rec.view(y)?);
    let mut params = Params {
        rows: u32_of(rows, "rows")?,
        cols: u32_of(cols, "cols")?,
        a_off: av.off,
        a_stride: av.stride,
        b_off: 0,
        b_stride: 0,
        y_off: yv.off,
        y_stride: yv.stride,
        alpha,
        pad0: 0,
        pad1: 0,
        pad2: 0,
    };
    let mut bindings = vec![(1, av), (3, yv)];
    if let Some(b) = b {
        f32_only(&[(b, "second input")], "element-wise")?;
        check(same(b), || {
            format!("element-wise: `{}` is {:?} but output `{}` is {:?}", b.name(), b.shape(), y.name(), y.shape())
        })?;
        let bv = rec.view(b)?;
        params.b_off = bv.off;
        params.b_stride = bv.stride;
        bindings.push((2, bv));
    }
    let (gy, gz) = rows_grid(params.rows);
    let gx = u32_of(cols.div_ceil(WG as usize), "workgroups")?;
    let label = format!("elementwise {}", y.name());
    rec.dispatch(key(op, act), &label, &params, bindings, [gx, gy, gz])
}

/// `y = a`
pub fn copy(rec: &mut Recorder, a: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Copy, Activation::None, 0.0, a, None, y)
}
/// `y = a + b`
pub fn add(rec: &mut Recorder, a: &Tensor, b: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Add, Activation::None, 0.0, a, Some(b), y)
}
/// `y = a · b`
pub fn mul(rec: &mut Recorder, a: &Tensor, b: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Mul, Activation::None, 0.0, a, Some(b), y)
}
/// `y += alpha · a` (residual add with alpha = 1)
pub fn axpy(rec: &mut Recorder, alpha: f32, a: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Axpy, Activation::None, alpha, a, None, y)
}
/// `y = alpha · a`
pub fn scale(rec: &mut Recorder, alpha: f32, a: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Scale, Activation::None, alpha, a, None, y)
}
/// `y = silu(gate) · up` (the SwiGLU MLP's gate)
pub fn swiglu(rec: &mut Recorder, gate: &Tensor, up: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::SwiGlu, Activation::None, 0.0, gate, Some(up), y)
}
/// `y = act(a)`
pub fn activation(rec: &mut Recorder, act: Activation, a: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::Act, act, 0.0, a, None, y)
}
/// `y = dy · act'(x)`: the gradient of an activation's input from its output's `dy` and its input
/// `x` (the backward pass of `y = act(x)`).
pub fn activation_grad(rec: &mut Recorder, act: Activation, x: &Tensor, dy: &Tensor, y: &Tensor) -> Result<()> {
    record(rec, Op::ActGrad, act, 0.0, x, Some(dy), y)
}
/// One forward-Euler step of the flow: `x += dt · v`.
pub fn euler_step(rec: &mut Recorder, dt: f32, v: &Tensor, x: &Tensor) -> Result<()> {
    axpy(rec, dt, v, x)
}
