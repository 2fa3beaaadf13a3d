//! What a policy is, for clients: its cameras, chunk shape, state and datasets.

use worldtokens_loader::{Architecture, Package};

#[derive(Clone, Debug)]
pub struct Metadata {
    /// The camera names, in the order requests give their views.
    pub cameras: Vec<String>,
    /// The policy's own `image_size` resize, [W, H], when it has one.
    pub image_size: Option<[usize; 2]>,
    pub action_horizon: usize,
    pub action_dim: usize,
    /// 0 when the policy has no state encoder.
    pub state_dim: usize,
    /// The datasets of the statistics file (the possible `unnorm_key`s), and the default one.
    pub datasets: Vec<String>,
    pub default_dataset: Option<String>,
    pub architecture: &'static str,
    pub random_weights: bool,
    /// The adapter the policy runs on, in words.
    pub adapter: String,
    /// The longest instruction, in tokens, the compiled steps take.
    pub max_instruction_tokens: usize,
    /// The longest instruction, in bytes, worth tokenizing: no longer text fits the compiled
    /// steps' token limit (checked before tokenizing, so a huge instruction costs nothing).
    pub max_instruction_bytes: usize,
}

impl Metadata {
    pub fn of(package: &Package, adapter: String, max_instruction_tokens: usize) -> Metadata {
        let datasets = statistics_text(package)
            .and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok())
            .and_then(|v| v.as_object().map(|o| o.keys().cloned().collect()))
            .unwrap_or_default();
        let cfg = &package.policy;
        Metadata {
            cameras: cfg.cameras.clone(),
            image_size: cfg.image_size,
            action_horizon: cfg.action_head.action_horizon,
            action_dim: cfg.action_head.action_dim,
            state_dim: cfg.action_head.state_dim,
            datasets,
            default_dataset: cfg.statistics_dataset.clone(),
            architecture: match cfg.architecture {
                Architecture::WorldTokens => "world_tokens",
                Architecture::QwenGr00t => "qwen_gr00t",
            },
            random_weights: package.random_weights(),
            adapter,
            max_instruction_tokens,
            // Each token stands for at most `max_token_bytes` bytes; 3× covers what Unicode
            // normalization can expand a text by before the tokenizer's model sees it.
            max_instruction_bytes: max_instruction_tokens
                .saturating_mul(package.tokenizer.max_token_bytes())
                .saturating_mul(3)
                .max(1024),
        }
    }
}

/// The statistics file's text, when the package has one.
pub(crate) fn statistics_text(p: &Package) -> Option<&str> {
    p.files.iter().find(|(n, _)| *n == p.policy.statistics_file).map(|(_, t)| t.as_str())
}
