//! A control step through the C ABI against the same step through Rust, in one run: the built-in
//! `small` policy opened twice on the same adapter (two handles, two device threads), stepped in
//! alternation (C, Rust, C, Rust, …) so drift in the machine's speed falls on both alike; prints
//! each path's median and the ratio C / Rust (docs/BENCHMARKS.md, "The C ABI").
//!
//!     cargo bench -p worldtokens-capi --bench step [-- --iters 30 --software]

use std::time::Instant;
use worldtokens_capi::*;
use worldtokens_engine::DeviceOptions;
use worldtokens_models::tools::presets::{sample_views, SAMPLE_INSTRUCTION};
use worldtokens_runtime::{cache, Options, Request, Runner, State};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let iters: usize = arg("--iters").map_or(30, |v| v.parse().expect("--iters takes a count"));
    let software = std::env::args().any(|a| a == "--software");
    let model = cache::preset_package("small", &mut |_, _| {}).expect("the built-in `small` policy");
    let views = sample_views();
    let device = DeviceOptions { software, tuning_cache: Some(cache::folder()), ..Default::default() };
    let rust = Runner::start(Options::new(device, model.clone())).expect("open the policy through Rust");
    let m = rust.metadata.clone();
    let state = vec![0.25f32; m.state_dim];

    let path = std::ffi::CString::new(model.to_str().expect("a UTF-8 cache path")).unwrap();
    let options = wt_open_options {
        adapter: std::ptr::null(),
        software,
        dtype: std::ptr::null(),
        seed: 0,
        max_instruction_tokens: 0,
        view_sizes: std::ptr::null(),
        view_count: 0,
    };
    let mut c: *mut wt_policy = std::ptr::null_mut();
    let status = unsafe { wt_policy_open(path.as_ptr(), &options, &mut c, std::ptr::null_mut()) };
    assert_eq!(status, wt_status::WT_OK, "open the policy through the C ABI");
    let c_views: Vec<wt_view> = views
        .iter()
        .map(|v| wt_view {
            data: v.data.as_ptr(),
            height: v.height as u32,
            width: v.width as u32,
            row_stride: 3 * v.width,
        })
        .collect();
    let instruction = std::ffi::CString::new(SAMPLE_INSTRUCTION).unwrap();
    let step = wt_step {
        views: c_views.as_ptr(),
        view_count: c_views.len(),
        instruction: instruction.as_ptr(),
        state: if m.state_dim > 0 { state.as_ptr() } else { std::ptr::null() },
        state_len: m.state_dim,
        skip_state: false,
        noise: std::ptr::null(),
        noise_len: 0,
        has_seed: true,
        seed: 7,
        unnorm_key: std::ptr::null(),
        prev_actions: std::ptr::null(),
        prev_actions_len: 0,
        inference_delay: 0,
        prefix_horizon: 0,
        prefix_schedule: std::ptr::null(),
        max_guidance: 0.0,
    };
    let mut actions = vec![0f32; m.action_horizon * m.action_dim];
    let c_step = |out: &mut [f32]| {
        let s = unsafe { wt_policy_act(c, &step, out.as_mut_ptr(), out.len(), std::ptr::null_mut()) };
        assert_eq!(s, wt_status::WT_OK);
    };
    let rust_step = || {
        let req = Request {
            state: if m.state_dim > 0 { State::Given(state.clone()) } else { State::Absent },
            seed: Some(7),
            ..Request::new(views.clone(), SAMPLE_INSTRUCTION)
        };
        rust.act(req).expect("a step through Rust").chunk.actions
    };
    // Warm-up: each handle compiles its step once.
    c_step(&mut actions);
    let want = rust_step();
    assert_eq!(actions, want, "the C ABI and Rust give the same chunk for the same seed");
    let (mut c_ms, mut rust_ms) = (Vec::new(), Vec::new());
    for _ in 0..iters {
        let t = Instant::now();
        c_step(&mut actions);
        c_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        std::hint::black_box(rust_step());
        rust_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    unsafe { wt_policy_close(c) };
    let (c_med, rust_med) = (median(c_ms), median(rust_ms));
    println!("adapter: {}", m.adapter);
    println!("small, {iters} steps each, alternating: C ABI median {c_med:.2} ms, Rust median {rust_med:.2} ms, ratio C/Rust {:.3}", c_med / rust_med);
}
