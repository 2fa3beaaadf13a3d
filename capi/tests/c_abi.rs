//! The C ABI as C and C++ programs use it: this build's libraries installed by `install.sh` into a
//! temporary prefix; the C example (`examples/c/act.c`) built through pkg-config, shared and
//! static, and its actions compared with `worldtokens act` for the same inputs and seed; the C++
//! controller built through CMake and run; the C example and a stress and error-path program
//! (`tests/c/stress.c`) under AddressSanitizer and UndefinedBehaviorSanitizer.
//!
//! Needs a C and a C++ compiler, pkg-config and CMake (.ci/run installs them), and the CLI built
//! beside this test (`cargo test --workspace` builds it).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use worldtokens_loader::writer::StoreDtype;
use worldtokens_models::tools::presets::{preset, synth_package};

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Where cargo put this build's libraries: beside the test executable (`target/<profile>/deps`).
fn build_dir() -> PathBuf {
    std::env::current_exe().unwrap().parent().unwrap().to_path_buf()
}

/// This test run's scratch folder.
fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("wt-capi-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

/// The libraries, headers, pkg-config files and CMake package, installed as a user installs them.
fn prefix() -> &'static Path {
    static PREFIX: OnceLock<PathBuf> = OnceLock::new();
    PREFIX.get_or_init(|| {
        let prefix = scratch().join("prefix");
        let out = Command::new("sh")
            .arg(crate_dir().join("install.sh"))
            .arg("--lib-dir")
            .arg(build_dir())
            .arg("--prefix")
            .arg(&prefix)
            .output()
            .unwrap();
        check("install.sh", &out);
        prefix
    })
}

/// The `tiny` random-weight package (2 cameras, a 7-value state, 8 × 7 chunks).
fn tiny() -> &'static Path {
    static TINY: OnceLock<PathBuf> = OnceLock::new();
    TINY.get_or_init(|| {
        let dir = scratch().join("tiny");
        synth_package(&preset("tiny").unwrap(), &dir, 0, StoreDtype::BF16, &mut |_, _| {}).unwrap();
        dir
    })
}

fn views() -> [PathBuf; 2] {
    let dir = worldtokens_test_support::fixture("qwen3vl/tiny-a");
    [dir.join("view0.png"), dir.join("view1.png")]
}

const STATE: &str = "0.1,-0.2,0.3,-0.4,0.5,-0.6,0.7";

/// A program's run that must succeed; its output is shown either way.
fn check(what: &str, out: &Output) {
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("--- {what}\n{stdout}{stderr}");
    assert!(out.status.success(), "{what} failed ({}):\n{stdout}\n{stderr}", out.status);
}

/// A tool the test needs, or a failure that says how to get it.
fn tool(name: &str) -> Command {
    let found = Command::new(name).arg("--version").output().is_ok_and(|o| o.status.success());
    assert!(found, "`{name}` is needed to build the C/C++ examples: `apt-get install -y gcc g++ pkg-config cmake`");
    Command::new(name)
}

fn pkg_config(package: &str) -> Vec<String> {
    let out = tool("pkg-config")
        .args(["--cflags", "--libs", package])
        .env("PKG_CONFIG_PATH", prefix().join("lib/pkgconfig"))
        .output()
        .unwrap();
    check(&format!("pkg-config {package}"), &out);
    String::from_utf8(out.stdout).unwrap().split_whitespace().map(str::to_string).collect()
}

/// A C program compiled warning-free against the installed library.
fn compile_c(source: &Path, exe: &str, package: &str, extra: &[&str]) -> PathBuf {
    let exe = scratch().join(exe);
    let out = tool("cc")
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-g"])
        .args(extra)
        .arg(source)
        .args(pkg_config(package))
        .args(["-lpthread", "-lm", "-o"])
        .arg(&exe)
        .output()
        .unwrap();
    check(&format!("cc {}", source.display()), &out);
    exe
}

/// A program run against the installed shared library, with its own cache folder.
fn program(exe: &Path) -> Command {
    let mut c = Command::new(exe);
    c.env("LD_LIBRARY_PATH", prefix().join("lib")).env("WORLDTOKENS_CACHE", scratch().join("cache"));
    c
}

/// The action chunk `act.c` printed: one action per line.
fn c_actions(out: &Output) -> Vec<f32> {
    String::from_utf8_lossy(&out.stdout).split_whitespace().map(|v| v.parse().unwrap()).collect()
}

fn act_args(c: &mut Command, seed: &str) {
    act_args_for(c, tiny(), seed);
}

fn act_args_for(c: &mut Command, model: &Path, seed: &str) {
    let [v0, v1] = views();
    c.arg("--model").arg(model).args(["--seed", seed, "--state", STATE]);
    c.arg("--image").arg(v0).arg("--image").arg(v1);
}

/// The chunk `worldtokens act --json` gives for `model` and `seed` (the CLI the tests compare with).
fn cli_actions(cli: &Path, model: &Path, seed: &str) -> Vec<f32> {
    let mut c = Command::new(cli);
    c.args(["act", "--json"]).env("WORLDTOKENS_CACHE", scratch().join("cache"));
    act_args_for(&mut c, model, seed);
    let out = c.output().unwrap();
    check(&format!("worldtokens act --model {}", model.display()), &out);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    json["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32))
        .collect()
}

#[test]
fn the_c_example_prints_the_actions_of_the_cli() {
    let cli = build_dir().parent().unwrap().join("worldtokens");
    assert!(
        cli.is_file(),
        "{} is missing: `cargo test --workspace` builds the CLI this test compares with",
        cli.display()
    );
    let want = cli_actions(&cli, tiny(), "11");
    assert_eq!(want.len(), 8 * 7);
    let source = crate_dir().join("examples/c/act.c");
    for (package, exe) in [("worldtokens", "act"), ("worldtokens-static", "act-static")] {
        let exe = compile_c(&source, exe, package, &[]);
        let mut c = program(&exe);
        act_args(&mut c, "11");
        let out = c.output().unwrap();
        check(&format!("act.c linked through {package}"), &out);
        // The same kernels on the same adapter with the same noise: bit-identical.
        assert_eq!(c_actions(&out), want, "act.c ({package}) and `worldtokens act` differ");
    }
    // Another seed, another chunk: the seed reaches the step.
    let mut c = program(&scratch().join("act"));
    act_args(&mut c, "12");
    let out = c.output().unwrap();
    check("act.c --seed 12", &out);
    assert_ne!(c_actions(&out), want, "seeds 11 and 12 gave the same chunk");
    // A quantized file (int4, groups of 32) opens through the C ABI unchanged and acts as the CLI does.
    let q = scratch().join("tiny-int4.wt.safetensors");
    let _ = std::fs::remove_file(&q);
    let mut c = Command::new(&cli);
    c.arg("convert").arg(tiny()).arg("--out").arg(&q).args(["--quantize", "int4", "--group", "32"]);
    check("worldtokens convert --quantize int4", &c.output().unwrap());
    let cli_int4 = cli_actions(&cli, &q, "11");
    let mut c = program(&scratch().join("act"));
    act_args_for(&mut c, &q, "11");
    let out = c.output().unwrap();
    check("act.c on the int4 file", &out);
    assert_eq!(c_actions(&out), cli_int4, "act.c and `worldtokens act` differ on a quantized file");
    assert_ne!(cli_int4, want, "the int4 file acted exactly as bf16");
}

#[test]
fn the_cpp_controller_builds_with_cmake_and_keeps_its_rate() {
    let build = scratch().join("controller-build");
    let out = tool("cmake")
        .arg("-S")
        .arg(crate_dir().join("examples/cpp"))
        .arg("-B")
        .arg(&build)
        .arg(format!("-DCMAKE_PREFIX_PATH={}", prefix().display()))
        .output()
        .unwrap();
    check("cmake configure", &out);
    let out = tool("cmake").arg("--build").arg(&build).output().unwrap();
    check("cmake --build", &out);
    let [v0, v1] = views();
    let out = program(&build.join("controller"))
        .arg("--model")
        .arg(tiny())
        .args(["--hz", "20", "--chunks", "3", "--image"])
        .arg(v0)
        .arg("--image")
        .arg(v1)
        .output()
        .unwrap();
    check("controller", &out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("chunk 3: computed in"), "{stdout}");
    assert!(stdout.contains("3 chunks, ") && stdout.contains("deadline miss(es)"), "{stdout}");
}

/// The driver library of the Vulkan ICD file `VK_ICD_FILENAMES` selects, if one is selected.
fn icd_driver() -> Option<String> {
    let file = std::env::var("VK_ICD_FILENAMES").ok()?;
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(file.split(':').next()?).ok()?).ok()?;
    json["ICD"]["library_path"].as_str().map(str::to_string)
}

#[test]
fn the_c_programs_are_clean_under_address_and_undefined_behaviour_sanitizers() {
    let sanitize = ["-fsanitize=address,undefined", "-fno-sanitize-recover=undefined", "-fno-omit-frame-pointer"];
    let supp = crate_dir().join("tests/c/lsan.supp");
    let sanitized = |exe: &Path| {
        let mut c = program(exe);
        c.env("ASAN_OPTIONS", "detect_leaks=1:halt_on_error=1")
            .env("LSAN_OPTIONS", format!("suppressions={}:print_suppressions=0", supp.display()))
            .env("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1");
        c
    };
    let clean = |what: &str, out: &Output| {
        check(what, out);
        let stderr = String::from_utf8_lossy(&out.stderr);
        for report in ["ERROR: AddressSanitizer", "ERROR: LeakSanitizer", "runtime error:"] {
            assert!(!stderr.contains(report), "{what}: a sanitizer report\n{stderr}");
        }
    };
    // The Vulkan driver the ICD file names stays loaded until exit: the loader unloads it when the
    // last instance goes, and LeakSanitizer cannot name a module that is gone, so lavapipe's own
    // allocations would show as leaks of an unknown module that no suppression can match.
    let mut sanitize: Vec<String> = sanitize.iter().map(|s| s.to_string()).collect();
    if let Some(driver) = icd_driver() {
        sanitize.extend(["-Wl,--no-as-needed".to_string(), driver, "-Wl,--as-needed".to_string()]);
    }
    let sanitize: Vec<&str> = sanitize.iter().map(String::as_str).collect();
    let act = compile_c(&crate_dir().join("examples/c/act.c"), "act-sanitized", "worldtokens", &sanitize);
    let mut c = sanitized(&act);
    act_args(&mut c, "5");
    clean("act.c under ASan + UBSan", &c.output().unwrap());

    let stress = compile_c(&crate_dir().join("tests/c/stress.c"), "stress", "worldtokens", &sanitize);
    let [v0, v1] = views();
    let out = sanitized(&stress).arg(tiny()).arg(v0).arg(v1).arg("100").output().unwrap();
    clean("stress.c under ASan + UBSan", &out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("opened and closed 100 times") && stdout.contains("all checks passed"), "{stdout}");
}
