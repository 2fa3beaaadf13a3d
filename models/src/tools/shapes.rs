//! The policy's GEMM and attention shapes at the paper's geometry (two 224×224 views, a ~20-token
//! instruction), for the kernel benchmarks: the criterion benches and `worldtokens kernels` time
//! these.

use worldtokens_engine::probe::AttentionCase;

/// The GEMMs that dominate each part of the policy at its deployed geometry, as the fused graph
/// dispatches them (stacked projections, docs/BENCHMARKS.md "Dispatches per control step"):
/// (label, M, K, N). A gated pair (text gate | up) is timed as its plain GEMM of 2N weight rows,
/// the same FLOPs; the adapter's batched context K | V is timed per block.
pub const POLICY_GEMM_SHAPES: &[(&str, usize, usize, usize)] = &[
    ("vision q|k|v", 512, 1024, 3072),
    ("vision fc1", 512, 1024, 4096),
    ("text q|k|v", 170, 2048, 4096),
    ("text o", 170, 2048, 2048),
    ("text gate|up", 170, 2048, 12288),
    ("adapter q, o, fc", 256, 2048, 2048),
    ("adapter context K|V, a block", 170, 2048, 4096),
    ("head ffn", 41, 768, 3072),
    ("head q|k|v", 41, 768, 2304),
    ("head encoder K|V, 8 blocks", 256, 2048, 12288),
];

/// The policy's attention shapes: (label, Sq, Skv, heads, kv_heads, head_dim, causal, segment).
pub const POLICY_ATTENTION: &[AttentionCase] = &[
    ("vision 2x256 segments", 512, 512, 16, 16, 64, false, Some(256)),
    ("text causal GQA", 170, 170, 16, 8, 128, true, None),
    ("adapter cross", 256, 170, 8, 8, 256, false, None),
    ("head cross", 41, 256, 12, 12, 64, false, None),
];
