//! What both GEMM kernels share: the epilogue, the fused prologue, batches, the Euler output and
//! the parameter block (`shaders/gemm_params.wgsl`).

use super::super::norm::{FiniteFlag, Norm, NormKind};
use super::super::support::{params, Activation};
use crate::tensor::Tensor;

/// What happens to `x·Wᵀ + b` before it is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Epilogue {
    pub act: Activation,
    /// Add into y (a residual connection) instead of overwriting it.
    pub accumulate: bool,
    /// Gated linear unit: W (and b) hold 2N rows, a gate's N then an up projection's N, and
    /// `y = act(x·W_gateᵀ + b_gate) · (x·W_upᵀ + b_up)` (SwiGLU with `act` SiLU).
    pub glu: bool,
}

impl Epilogue {
    pub const NONE: Epilogue = Epilogue { act: Activation::None, accumulate: false, glu: false };
    pub const RESIDUAL: Epilogue = Epilogue { act: Activation::None, accumulate: true, glu: false };
    /// SwiGLU: `silu(gate) · up` of a gate | up stacked weight.
    pub const SWIGLU: Epilogue = Epilogue { act: Activation::Silu, accumulate: false, glu: true };
    pub fn act(act: Activation) -> Epilogue {
        Epilogue { act, accumulate: false, glu: false }
    }
}

params! {
    struct Params {
        m: u32,
        n: u32,
        k: u32,
        x_off: u32,
        x_stride: u32,
        w_off: u32,
        w_stride: u32,
        y_off: u32,
        y_stride: u32,
        b_off: u32,
        nw_off: u32,
        nb_off: u32,
        scale_off: u32,
        shift_off: u32,
        /// Row stride of the modulation vectors; 0 broadcasts one (scale, shift) pair to every row.
        mod_stride: u32,
        /// Rows sharing one modulation row; ignored when mod_stride = 0.
        mod_group: u32,
        eps: f32,
        flag_slot: u32,
        /// Batches (grid z): batch z reads x, W, b and the norm's weights that far on, in elements
        /// (W in rows), and writes y that far on. One dispatch for several layers of one shape, e.g.
        /// every block's cross-attention K/V of one shared context, each with its own context norm.
        x_bs: u32,
        w_bs: u32,
        y_bs: u32,
        b_bs: u32,
        n_bs: u32,
        /// EULER: the second output x += e_scale · y (an Euler step of the flow in the GEMM that
        /// computes its velocity), at element e_off, row stride e_stride.
        e_off: u32,
        e_stride: u32,
        e_scale: f32,
        /// A quantized W's scales (binding 10): the index of the view's first row's first scale,
        /// and (int4) log2 of the group size (shaders/weights.wgsl).
        s_off: u32,
        g_shift: u32,
    }
}

/// A second output of a GEMM: `target += dt · y` once y is stored (an Euler step of a flow whose
/// velocity the GEMM computes), target shaped as y.
#[derive(Clone, Copy, Debug)]
pub struct Euler<'a> {
    pub target: &'a Tensor,
    pub dt: f32,
}

/// Several GEMMs of one shape in one dispatch: batch `i` of `count` reads x, W, b and the fused
/// norm's weight and bias `i` strides on, and writes y `i·y` elements on. Strides are in elements
/// of the views' buffers (W's in rows); 0 shares a tensor between batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Batch {
    pub count: usize,
    pub x: usize,
    pub w_rows: usize,
    pub y: usize,
    pub bias: usize,
    pub norm: usize,
}

/// What a GEMM fuses beside its epilogue (its parts, without the tensors): the norm before it and
/// the Euler output after it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub(crate) struct Prologue {
    /// 0 none, 1 LayerNorm, 2 RMSNorm (the shader's NORM).
    pub kind: u32,
    pub affine: bool,
    pub bias: bool,
    pub modulate: bool,
    pub flag: bool,
    /// The EULER second output.
    pub euler: bool,
}

impl Prologue {
    pub(crate) fn of(n: Option<(&Norm, Option<FiniteFlag>)>) -> Prologue {
        match n {
            None => Prologue::default(),
            Some((n, flag)) => Prologue {
                kind: if n.kind == NormKind::Layer { 1 } else { 2 },
                affine: n.weight.is_some(),
                bias: n.bias.is_some(),
                modulate: n.modulation.is_some(),
                flag: flag.is_some(),
                euler: false,
            },
        }
    }

    /// Its shader defines.
    pub(crate) fn defines(self) -> [(&'static str, u32); 6] {
        [
            ("NORM", self.kind),
            ("NAFFINE", self.affine as u32),
            ("NBIAS", self.bias as u32),
            ("NMOD", self.modulate as u32),
            ("FLAG", self.flag as u32),
            ("EULER", self.euler as u32),
        ]
    }

    /// What the models fuse: LayerNorm with weight and bias, RMSNorm with a weight, the
    /// AdaLN-modulated and the plain LayerNorm, each with and without a finite flag; or the
    /// Euler output without a norm.
    pub(crate) fn all() -> Vec<Prologue> {
        let mut v = vec![Prologue::default(), Prologue { euler: true, ..Prologue::default() }];
        for flag in [false, true] {
            for (kind, affine, bias, modulate) in
                [(1, true, true, false), (2, true, false, false), (1, false, false, true), (1, false, false, false)]
            {
                v.push(Prologue { kind, affine, bias, modulate, flag, euler: false });
            }
        }
        v
    }

    /// Whether an epilogue goes with these parts: a layer after a norm, or with an Euler output,
    /// overwrites its output and is not gated.
    pub(crate) fn admits(self, ep: Epilogue) -> bool {
        (self.kind == 0 || !ep.accumulate) && (!self.euler || (!ep.accumulate && !ep.glu))
    }
}

/// What a GEMM specialization fuses, whichever kernel runs it: the weight's storage dtype, a
/// bias, the prologue (norm, Euler output) and the epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Variant {
    /// The shader's WDT (0 f32, 1 f16, 2 bf16, 3 int8, 4 int4).
    pub wdt: u32,
    pub bias: bool,
    pub norm: Prologue,
    pub ep: Epilogue,
}

impl Variant {
    /// Every variant the models can record: each dtype, with and without a bias, each prologue
    /// of [`Prologue::all`] with each epilogue it admits (a gated unit overwrites its output, a
    /// layer after a norm never accumulates).
    pub(crate) fn all() -> Vec<Variant> {
        let mut v = Vec::new();
        for wdt in 0..5 {
            for bias in [false, true] {
                for norm in Prologue::all() {
                    for act in Activation::ALL {
                        for (accumulate, glu) in [(false, false), (true, false), (false, true)] {
                            let ep = Epilogue { act, accumulate, glu };
                            if norm.admits(ep) {
                                v.push(Variant { wdt, bias, norm, ep });
                            }
                        }
                    }
                }
            }
        }
        v
    }

    /// Its shader defines, the same for both GEMM kernels (W bound at 2).
    pub(crate) fn defines(self) -> impl Iterator<Item = (&'static str, u32)> {
        [
            ("WDT", self.wdt),
            ("BIAS", self.bias as u32),
            ("ACT", self.ep.act.id()),
            ("ACCUM", self.ep.accumulate as u32),
            ("GLU", self.ep.glu as u32),
            ("W_BINDING", 2),
        ]
        .into_iter()
        .chain(self.norm.defines())
    }
}
