//! include/worldtokens.h is what cbindgen makes of src/ (regenerate with WORLDTOKENS_BLESS=1), and
//! it and the C++ wrapper compile warning-free as C99 and C++17 under -Wall -Wextra -Werror
//! -pedantic.

use std::path::{Path, PathBuf};
use std::process::Command;

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn the_header_is_what_cbindgen_makes_of_the_sources() {
    let dir = crate_dir();
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).unwrap();
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen reads src/")
        .write(&mut generated);
    let generated = String::from_utf8(generated).unwrap();
    let path = dir.join("include/worldtokens.h");
    if std::env::var_os("WORLDTOKENS_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "include/worldtokens.h is stale: the C ABI in src/ changed. Regenerate it with \
         `WORLDTOKENS_BLESS=1 cargo test -p worldtokens-capi --test header` and commit it"
    );
}

/// A compiler run that must succeed without a diagnostic.
fn compiles_clean(compiler: &str, args: &[&str], source: &Path) {
    let out = Command::new(compiler)
        .args(args)
        .arg("-I")
        .arg(crate_dir().join("include"))
        .args(["-Wall", "-Wextra", "-Werror", "-pedantic", "-fsyntax-only"])
        .arg(source)
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{compiler}` ({e}): these tests need a C and a C++ compiler"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.trim().is_empty(), "{compiler} {args:?} {}:\n{stderr}", source.display());
}

#[test]
fn the_headers_compile_warning_free_as_c99_and_cpp17() {
    let dir = std::env::temp_dir().join(format!("wt-capi-headers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let c = dir.join("include.c");
    std::fs::write(
        &c,
        "#include <worldtokens.h>\nint main(void) { return wt_abi_version() == WT_ABI_VERSION ? 0 : 1; }\n",
    )
    .unwrap();
    compiles_clean("cc", &["-std=c99"], &c);
    let cpp = dir.join("include.cpp");
    std::fs::write(
        &cpp,
        "#include <worldtokens.hpp>\nint main() { return wt::abi_version() == WT_ABI_VERSION ? 0 : 1; }\n",
    )
    .unwrap();
    compiles_clean("c++", &["-std=c++17"], &cpp);
    // The C header alone is valid C++ too (its extern "C" guard).
    let plain = dir.join("plain.cpp");
    std::fs::write(&plain, "#include <worldtokens.h>\nint main() { return 0; }\n").unwrap();
    compiles_clean("c++", &["-std=c++17"], &plain);
    let _ = std::fs::remove_dir_all(&dir);
}
