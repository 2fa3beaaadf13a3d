//! The manifest lists exactly the tensors `save_pretrained` wrote (the tiny fixtures, whose unused
//! lm_head was dropped), with their shapes; and the 2B manifest has the parameter count of the real
//! checkpoint (docs/REFERENCE.md §2.4: 2,127,532,032 unique parameters, the tied head included once).

mod common;

use common::fixture;
use worldtokens_loader::{Checkpoint, Qwen3VlConfig};
use worldtokens_models::qwen3vl::manifest::manifest;

#[test]
fn manifest_matches_save_pretrained() {
    for name in ["tiny-a", "tiny-b"] {
        let dir = fixture(&format!("qwen3vl/{name}"));
        let cfg = Qwen3VlConfig::open(&dir).unwrap();
        let ck = Checkpoint::open(&dir).unwrap();
        let mut want: Vec<(String, Vec<usize>)> =
            ck.names().iter().map(|n| (n.to_string(), ck.get(n).unwrap().shape.to_vec())).collect();
        let mut got: Vec<(String, Vec<usize>)> =
            manifest(&cfg).unwrap().into_iter().map(|w| (w.key, w.shape)).collect();
        want.sort();
        got.sort();
        assert_eq!(got, want, "{name}");
    }
}

#[test]
fn two_b_parameter_count() {
    let cfg = Qwen3VlConfig::qwen3_vl_2b();
    let total: usize = manifest(&cfg).unwrap().iter().map(|w| w.elements()).sum();
    assert_eq!(total, 2_127_532_032);
}
