// Row movement by index:
//   SCATTER == 0 (gather):  y[i] = table[idx[i]]        for i < n   (table in dtype WDT: embedding rows)
//   SCATTER == 1 (scatter): y[idx[i]] = src[i]           (image embeddings into prompt slots)
//   SCATTER == 1, ACCUM:    y[idx[i]] += src[i]          (DeepStack injection into the residual stream)
// Rows are `cols` wide; offsets and strides in elements. An index past the table (gather) or past
// y's row count (scatter) is skipped rather than read or written out of bounds.
// Defines: WG, SCATTER, ACCUM, WDT (gather only), W_BINDING (= 1).

#params

#if SCATTER == 0
#include "weights.wgsl"
#else
@group(0) @binding(1) var<storage, read> src: array<f32>;
#endif
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let i = gid.y + gid.z * 65535u;
    if (c >= p.cols || i >= p.n) {
        return;
    }
    let j = idx[i];
#if SCATTER == 0
    if (j >= p.src_rows) {
        return;
    }
    y[p.y_off + i * p.y_stride + c] = load_w1(p.src_off + j * p.src_stride + c);
#else
    if (j >= p.y_rows) {
        return;
    }
    let v = src[p.src_off + i * p.src_stride + c];
    let yi = p.y_off + j * p.y_stride + c;
#if ACCUM
    y[yi] += v;
#else
    y[yi] = v;
#endif
#endif
}
