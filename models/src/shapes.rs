//! The policy's GEMM shapes at the paper's geometry (two 224×224 views, a ~20-token instruction),
//! for the kernel benchmarks: the criterion benches and `worldtokens kernels` time these.

/// The GEMMs that dominate each part of the policy at its deployed geometry: (label, M, K, N).
pub const POLICY_GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("vision qkv", 512, 1024, 3072),
    ("vision fc1", 512, 1024, 4096),
    ("text q/o", 170, 2048, 2048),
    ("text gate/up", 170, 2048, 6144),
    ("adapter", 256, 2048, 2048),
    ("head ffn", 41, 768, 3072),
];
