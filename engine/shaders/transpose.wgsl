// A weight matrix transposed into another weight tensor of the same storage dtype, bit for bit (the
// backward pass's GEMMs multiply by Wᵀ: dx = dy·W is the forward GEMM on the transposed matrix).
// Both sides are raw 32-bit words: WDT 0 (f32) one element per word, WDT 1 and 2 (f16, bf16) two
// 16-bit elements per word, the lower half first. One invocation per output word; the padding
// columns past the source's rows are written as zeros.
// Defines: WG, WDT.

#params

@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

#if WDT == 0
fn element(e: u32) -> u32 {
    return src[e];
}
#else
fn element(e: u32) -> u32 {
    return (src[e / 2u] >> (16u * (e % 2u))) & 0xffffu;
}
#endif

// The source element (row, col) as raw bits; zero outside the source.
fn at(row: u32, col: u32) -> u32 {
    if (row >= p.rows) {
        return 0u;
    }
    return element(p.src_off + row * p.src_stride + col);
}

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let word = gid.x;
    let out_row = gid.y + gid.z * 65535u;
    if (word >= p.words || out_row >= p.cols) {
        return;
    }
#if WDT == 0
    dst[p.dst_off + out_row * p.dst_stride + word] = at(word, out_row);
#else
    let j = 2u * word;
    let w = at(j, out_row) | (at(j + 1u, out_row) << 16u);
    dst[(p.dst_off + out_row * p.dst_stride) / 2u + word] = w;
#endif
}
