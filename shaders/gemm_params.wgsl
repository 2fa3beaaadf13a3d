// The parameters of both GEMM kernels (gemm.wgsl, gemm_tiled.wgsl): one Rust struct,
// `kernels::gemm::Params`, fills them for either.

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
    // Row stride of the modulation vectors; 0 broadcasts one (scale, shift) pair to every row.
    mod_stride: u32,
    // Rows sharing one modulation row; ignored when mod_stride = 0.
    mod_group: u32,
    eps: f32,
    flag_slot: u32,
    // Batches (grid z): batch z reads x, W, b and the norm's weights that far on, in elements
    // (W in rows), and writes y that far on. One dispatch for several layers of one shape, e.g.
    // every block's cross-attention K/V of one shared context, each with its own context norm.
    x_bs: u32,
    w_bs: u32,
    y_bs: u32,
    b_bs: u32,
    n_bs: u32,
    // EULER: the second output x += e_scale · y (an Euler step of the flow in the GEMM that
    // computes its velocity), at element e_off, row stride e_stride.
    e_off: u32,
    e_stride: u32,
    e_scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;

// This invocation's batch's offsets (set first thing in main).
var<private> xo: u32;
var<private> wo: u32;
var<private> yo: u32;
var<private> bo: u32;
var<private> nwo: u32;
var<private> nbo: u32;

fn set_batch(z: u32) {
    xo = p.x_off + z * p.x_bs;
    wo = p.w_off + z * p.w_bs * p.w_stride;
    yo = p.y_off + z * p.y_bs;
    bo = p.b_off + z * p.b_bs;
    nwo = p.nw_off + z * p.n_bs;
    nbo = p.nb_off + z * p.n_bs;
}
