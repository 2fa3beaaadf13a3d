//! `worldtokens`: the command-line tool of the worldtokens engine.

mod act;
mod bench;
mod builtin;
mod convert;
mod devices;
mod encode;
mod flags;
mod inspect;
mod json;
mod kernel_report;
mod kernels;
mod progress;
mod serve;
mod synth;
mod tune;

use clap::{Args, Parser, Subcommand};
use std::process::ExitCode;
use worldtokens_engine::wgpu;
use worldtokens_engine::{Autotune, DeviceOptions};

#[derive(Parser)]
#[command(
    name = "worldtokens",
    version,
    about = "World Tokens robot policies on any GPU backend (Vulkan, Metal, DX12, GL) through WebGPU",
    long_about = "World Tokens robot policies on any GPU backend (Vulkan, Metal, DX12, GL) through WebGPU, \
                  with hand-written WGSL kernels.\n\n\
                  Pick the adapter with --backend / --adapter / --software, or the usual wgpu variables \
                  WGPU_BACKEND and WGPU_ADAPTER_NAME.",
    after_help = "Examples:\n  \
                  worldtokens devices                      list adapters and the one the engine picks\n  \
                  worldtokens kernels                      GEMM GFLOPS and dispatch overhead at the policy's shapes\n  \
                  worldtokens --software kernels --json    the same on the software adapter, as JSON\n  \
                  worldtokens --backend metal devices      only Metal adapters\n  \
                  worldtokens encode --model DIR --image a.png --instruction \"pick up the cup\"\n  \
                  worldtokens act                          one control step of the built-in policy (random weights)\n  \
                  worldtokens bench                        latency of the built-in policy by the paper's protocol\n  \
                  worldtokens synth --preset tiny --out tiny && worldtokens convert tiny --out tiny.wt.safetensors"
)]
struct Cli {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args)]
struct DeviceArgs {
    /// Backend to use: vulkan, metal, dx12 or gl (default: WGPU_BACKEND, else all)
    #[arg(long, global = true, value_parser = parse_backend)]
    backend: Option<wgpu::Backends>,
    /// Use the adapter whose name contains this text, or '#N' for the one `devices` numbers N (two
    /// GPUs of one model share a name) (default: WGPU_ADAPTER_NAME)
    #[arg(long, global = true)]
    adapter: Option<String>,
    /// Use a software adapter (lavapipe, llvmpipe, WARP)
    #[arg(long, global = true)]
    software: bool,
    /// Leave optional features (f16, subgroups, timestamps) off, to check the fallbacks
    #[arg(long, global = true)]
    no_optional_features: bool,
    /// When kernels are measured on this adapter: auto (hardware adapters measure each new shape
    /// once; choices cached in the cache folder's kernels/), on (any adapter with timestamps),
    /// force (measure again), off (the fixed table). Default: WORLDTOKENS_TUNE, else auto
    #[arg(long, global = true, value_parser = parse_tune)]
    tune: Option<Autotune>,
}

impl DeviceArgs {
    fn options(&self) -> DeviceOptions {
        DeviceOptions {
            backends: self.backend,
            adapter_name: self.adapter.clone(),
            software: self.software,
            no_optional_features: self.no_optional_features,
            autotune: self.tune,
            tuning_cache: Some(worldtokens_runtime::cache::folder()),
            ..Default::default()
        }
    }
}

fn parse_tune(s: &str) -> Result<Autotune, String> {
    Autotune::parse(s).map_err(|_| format!("unknown tuning mode `{s}`; use auto, on, force or off"))
}

fn parse_backend(s: &str) -> Result<wgpu::Backends, String> {
    match s.to_ascii_lowercase().as_str() {
        "vulkan" | "vk" => Ok(wgpu::Backends::VULKAN),
        "metal" | "mtl" => Ok(wgpu::Backends::METAL),
        "dx12" | "d3d12" => Ok(wgpu::Backends::DX12),
        "gl" | "gles" | "opengl" => Ok(wgpu::Backends::GL),
        _ => Err(format!("unknown backend `{s}`; use vulkan, metal, dx12 or gl")),
    }
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter wgpu finds, its features and limits, and the one the engine would pick
    #[command(after_help = "Example:\n  worldtokens devices --json | jq '.adapters[].name'")]
    Devices {
        /// Print one JSON object instead of text
        #[arg(long)]
        json: bool,
    },
    /// Measure the engine's kernels at the policy's shapes on the selected adapter: GEMM GFLOPS
    /// per weight dtype, attention time and the per-dispatch cost of a replayed graph
    #[command(after_help = "Examples:\n  worldtokens kernels\n  worldtokens kernels --dtype f32 --iters 5\n  \
                            worldtokens --software kernels --json")]
    Kernels(kernels::KernelsArgs),
    /// Run the vision-language model (Qwen3-VL) of a Hugging Face checkpoint on camera views and an
    /// instruction: preprocessing, prompt, vision tower and language model in one submit
    #[command(
        after_help = "Example:\n  worldtokens encode --model ./Qwen3-VL-2B-Instruct --image agentview.png --image wrist.png \\\n                                --instruction \"put the bowl on the plate\" --dump features.safetensors"
    )]
    Encode(encode::EncodeArgs),
    /// One control step of a World Tokens policy package: camera views, instruction and state in,
    /// the action chunk out
    #[command(
        after_help = "Example:\n  worldtokens act --model ./my-policy --image agentview.png --image wrist.png \\\n    \
                            --instruction \"put the bowl on the plate\" --json"
    )]
    Act(act::ActArgs),
    /// Per-chunk latency by the paper's protocol: cold start, then median / p10 / p90 / max of the
    /// steady state, the VLM / adapter / head split from GPU timestamps, actions per second
    #[command(
        after_help = "Examples:\n  worldtokens bench                                  the built-in small policy (random weights)\n  \
                      worldtokens bench --preset full --iters 3 --warmup 1   the paper's geometry (synthesized once)\n  \
                      worldtokens bench --model policy.wt.safetensors --json\n  \
                      worldtokens bench --no-cache-conditioning            the cost of recomputing the conditioning"
    )]
    Bench(bench::BenchArgs),
    /// Measure the candidate kernels (register, tiled SIMT, f16 SIMT, cooperative-matrix GEMMs;
    /// row and flash attention) at every shape of a policy on this adapter, cache the fastest per
    /// adapter, driver and engine build, then bench the result. `act`, `bench` and `serve` read
    /// the cache; on hardware adapters they measure shapes it lacks on their own
    #[command(
        after_help = "Examples:\n  worldtokens tune                                   the built-in small policy\n  \
                      worldtokens tune --preset full --iters 3\n  \
                      worldtokens tune --model policy.wt.safetensors --force   measure again\n  \
                      worldtokens --software tune --preset tiny           software adapters tune only when asked"
    )]
    Tune(tune::TuneArgs),
    /// Convert a source package or a starVLA framework checkpoint (.safetensors or PyTorch .pt) to
    /// the engine's self-contained format: one memory-mappable file, matrices in the storage dtype
    #[command(after_help = "Examples:\n  worldtokens convert ./my-policy --out my-policy.wt.safetensors\n  \
                      worldtokens convert run/checkpoints/steps_30000_pytorch_model.pt --configs run/ --out policy.wt.safetensors\n  \
                      worldtokens convert policy.wt.safetensors --dtype f32 --out policy-f32.wt.safetensors")]
    Convert(convert::ConvertArgs),
    /// What a policy package or converted file holds: architecture, sizes, parameters and GPU bytes
    /// per part, DiT variant, cameras, normalization
    #[command(
        after_help = "Examples:\n  worldtokens inspect ./my-policy\n  worldtokens inspect policy.wt.safetensors --tensors"
    )]
    Inspect(inspect::InspectArgs),
    /// Write a random-weight policy package in the real layout and key names (presets: full = the
    /// paper's geometry, small, tiny), to benchmark and test without downloading weights
    #[command(after_help = "Examples:\n  worldtokens synth --preset tiny --out ./tiny-policy\n  \
                            worldtokens synth --preset full --out ./full-policy --seed 1")]
    Synth(synth::SynthArgs),
    /// Serve a policy to robot clients over openpi's websocket protocol (openpi-client's
    /// WebsocketClientPolicy connects unchanged) and starVLA's envelope, with GET /healthz
    #[command(after_help = "Examples:\n  worldtokens serve --model ./my-policy --port 8000\n  \
                            worldtokens serve --model policy.wt.safetensors --host 0.0.0.0 \\\n    \
                            --image-key observation/image --image-key observation/wrist_image\n\n\
                            Python client:\n  from openpi_client import websocket_client_policy\n  \
                            policy = websocket_client_policy.WebsocketClientPolicy(\"localhost\", 8000)\n  \
                            actions = policy.infer({\"observation/image\": img, \"observation/wrist_image\": wrist,\n  \
                                                    \"observation/state\": state, \"prompt\": \"pick up the cup\"})[\"actions\"]")]
    Serve(serve::ServeArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Devices { json } => devices::run(&cli.device.options(), *json),
        Command::Kernels(args) => kernels::run(&cli.device.options(), args),
        Command::Encode(args) => encode::run(&cli.device.options(), args),
        Command::Act(args) => act::run(&cli.device.options(), args),
        Command::Bench(args) => bench::run(&cli.device.options(), args, false),
        Command::Tune(args) => tune::run(cli.device.options(), args),
        Command::Convert(args) => convert::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Serve(args) => serve::run(cli.device.options(), args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
