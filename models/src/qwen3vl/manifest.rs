//! Every tensor a Qwen3-VL checkpoint holds for the policy, with its shape, from the config
//! (policy-reference.md §8.1): what loading expects, what synthesis writes, what conversion keeps.

use worldtokens_loader::Qwen3VlConfig;

/// (key, shape) of every tensor the engine reads (`lm_head.weight` is not among them).
pub fn manifest(cfg: &Qwen3VlConfig) -> Vec<(String, Vec<usize>)> {
    let v = &cfg.vision;
    let t = &cfg.text;
    let (d, f) = (v.hidden_size, v.intermediate_size);
    let wide = d * v.spatial_merge_size * v.spatial_merge_size;
    let mut m: Vec<(String, Vec<usize>)> = Vec::new();
    let mut add = |k: String, s: &[usize]| m.push((k, s.to_vec()));
    let vis = "model.visual";
    add(format!("{vis}.patch_embed.proj.weight"), &[d, 3, v.temporal_patch_size, v.patch_size, v.patch_size]);
    add(format!("{vis}.patch_embed.proj.bias"), &[d]);
    add(format!("{vis}.pos_embed.weight"), &[v.num_position_embeddings, d]);
    for i in 0..v.depth {
        let b = format!("{vis}.blocks.{i}");
        for n in ["norm1", "norm2"] {
            add(format!("{b}.{n}.weight"), &[d]);
            add(format!("{b}.{n}.bias"), &[d]);
        }
        for (n, o, inp) in
            [("attn.qkv", 3 * d, d), ("attn.proj", d, d), ("mlp.linear_fc1", f, d), ("mlp.linear_fc2", d, f)]
        {
            add(format!("{b}.{n}.weight"), &[o, inp]);
            add(format!("{b}.{n}.bias"), &[o]);
        }
    }
    let mut merger = |p: String, norm: usize| {
        add(format!("{p}.norm.weight"), &[norm]);
        add(format!("{p}.norm.bias"), &[norm]);
        add(format!("{p}.linear_fc1.weight"), &[wide, wide]);
        add(format!("{p}.linear_fc1.bias"), &[wide]);
        add(format!("{p}.linear_fc2.weight"), &[v.out_hidden_size, wide]);
        add(format!("{p}.linear_fc2.bias"), &[v.out_hidden_size]);
    };
    merger(format!("{vis}.merger"), d);
    for j in 0..v.deepstack_visual_indexes.len() {
        merger(format!("{vis}.deepstack_merger_list.{j}"), wide);
    }
    let lm = "model.language_model";
    let (h, hd, kv) = (t.hidden_size, t.head_dim, t.num_key_value_heads * t.head_dim);
    let q = t.num_attention_heads * hd;
    add(format!("{lm}.embed_tokens.weight"), &[t.vocab_size, h]);
    for l in 0..t.num_hidden_layers {
        let b = format!("{lm}.layers.{l}");
        add(format!("{b}.input_layernorm.weight"), &[h]);
        add(format!("{b}.self_attn.q_proj.weight"), &[q, h]);
        add(format!("{b}.self_attn.k_proj.weight"), &[kv, h]);
        add(format!("{b}.self_attn.v_proj.weight"), &[kv, h]);
        add(format!("{b}.self_attn.o_proj.weight"), &[h, q]);
        add(format!("{b}.self_attn.q_norm.weight"), &[hd]);
        add(format!("{b}.self_attn.k_norm.weight"), &[hd]);
        add(format!("{b}.post_attention_layernorm.weight"), &[h]);
        add(format!("{b}.mlp.gate_proj.weight"), &[t.intermediate_size, h]);
        add(format!("{b}.mlp.up_proj.weight"), &[t.intermediate_size, h]);
        add(format!("{b}.mlp.down_proj.weight"), &[h, t.intermediate_size]);
    }
    add(format!("{lm}.norm.weight"), &[h]);
    m
}
