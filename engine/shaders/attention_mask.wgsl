// The key masks both attention kernels share (after their Params and q/k/v/o bindings): query
// row i attends to keys [lo, hi) where
//   lo, hi = 0, S_kv                          by default (bidirectional / cross-attention),
//   lo, hi = ranges[2i], ranges[2i+1]         with RANGES (segments: one image per segment),
//   hi = min(hi, i + causal_shift + 1)        with CAUSAL,
// and with KEYMASK only keys whose keymask[j] != 0 (key padding). With RANGES,
// ranges[2·sq + 2b], ranges[2·sq + 2b + 1] is the host's union for query block b.

#if RANGES
@group(0) @binding(5) var<storage, read> ranges: array<u32>;
#endif
#if KEYMASK
@group(0) @binding(6) var<storage, read> keymask: array<u32>;
#endif

// (lo, hi) of query row r and (span_lo, span_hi), the union over block b of the rows r0 .. r0 +
// rows: the loop bounds, the same for the whole workgroup.
fn key_span(r: u32, b: u32, r0: u32, rows: u32) -> vec4<u32> {
    var lo = 0u;
    var hi = p.skv;
    var span_lo = 0u;
    var span_hi = p.skv;
#if RANGES
    lo = ranges[2u * r];
    hi = min(ranges[2u * r + 1u], p.skv);
    span_lo = ranges[2u * p.sq + 2u * b];
    span_hi = min(ranges[2u * p.sq + 2u * b + 1u], p.skv);
#endif
#if CAUSAL
    hi = min(hi, r + p.causal_shift + 1u);
    span_hi = min(span_hi, min(r0 + rows, p.sq) - 1u + p.causal_shift + 1u);
#endif
    return vec4<u32>(lo, hi, span_lo, span_hi);
}

// Whether key j (inside the row's range) is not padding.
fn key_kept(j: u32) -> bool {
#if KEYMASK
    return keymask[min(j, p.skv - 1u)] != 0u;
#else
    return true;
#endif
}
