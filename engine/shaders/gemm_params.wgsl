// The parameters of both GEMM kernels (gemm.wgsl, gemm_tiled.wgsl): one Rust struct,
// `kernels::gemm::Params`, fills them for either.

#params

// This invocation's batch's offsets (set first thing in main).
var<private> xo: u32;
var<private> wo: u32;
var<private> yo: u32;
var<private> bo: u32;
var<private> nwo: u32;
var<private> nbo: u32;
// An int8 weight's scale index of this batch's first W row (weights.wgsl).
var<private> so: u32;

fn set_batch(z: u32) {
    xo = p.x_off + z * p.x_bs;
    wo = p.w_off + z * p.w_bs * p.w_stride;
    yo = p.y_off + z * p.y_bs;
    bo = p.b_off + z * p.b_bs;
    nwo = p.nw_off + z * p.n_bs;
    nbo = p.nb_off + z * p.n_bs;
    so = p.s_off + z * p.w_bs;
}
