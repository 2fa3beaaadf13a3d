//! The cache folder (this binary's only test: it sets the process's environment): empty
//! variables count as unset, as XDG says, and a temp folder an interrupted synthesis left behind
//! (its process gone, or its process id repeated by this one, as a container's restart does)
//! neither blocks the built-in preset nor stays.

use std::path::PathBuf;
use worldtokens_runtime::cache;

#[test]
fn empty_variables_are_unset_and_abandoned_syntheses_are_cleared() {
    let root = std::env::temp_dir().join(format!("wt-cache-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::env::set_var("HOME", root.join("home"));
    std::env::set_var("WORLDTOKENS_CACHE", "");
    std::env::set_var("XDG_CACHE_HOME", "");
    assert_eq!(cache::folder(), root.join("home/.cache/worldtokens"), "empty variables must count as unset");
    std::env::set_var("XDG_CACHE_HOME", root.join("xdg"));
    assert_eq!(cache::folder(), root.join("xdg/worldtokens"));
    std::env::set_var("WORLDTOKENS_CACHE", root.join("cache"));
    assert_eq!(cache::folder(), root.join("cache"));

    // Interrupted runs: one whose process is gone (pid 0 is never a process), one with this
    // process's id, and one of a live process (pid 1) that must be left alone.
    let dir = cache::preset_folder("tiny");
    let name = dir.file_name().unwrap().to_string_lossy().into_owned();
    let left = |pid: u32| -> PathBuf { root.join("cache").join(format!(".{name}.partial-{pid}-12345")) };
    for pid in [0, std::process::id(), 1] {
        std::fs::create_dir_all(left(pid)).unwrap();
        std::fs::write(left(pid).join("config.json"), "{").unwrap();
    }
    assert!(!cache::has_preset("tiny"));
    let got = cache::preset_package("tiny", &mut |_, _| {}).unwrap();
    assert_eq!(got, dir);
    assert!(cache::has_preset("tiny"));
    assert!(!left(0).exists() && !left(std::process::id()).exists(), "abandoned temp folders stay");
    assert!(left(1).exists(), "a live process's temp folder was removed");
    let leftovers: Vec<_> = std::fs::read_dir(root.join("cache"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".partial-") && !n.contains("partial-1-"))
        .collect();
    assert!(leftovers.is_empty(), "the synthesis left {leftovers:?}");
    std::fs::remove_dir_all(&root).unwrap();
}
