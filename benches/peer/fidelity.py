#!/usr/bin/env python3
"""Fidelity of worldtokens against the PyTorch peer: the same package, views, instruction, state and
explicit noise through `worldtokens act --dtype f32 --dump` and the peer in f32 on the CPU; the
error of every stage the engine dumps, relative to the peer (the reference):

    rel_rms = max |engine − peer| / rms(peer)      rel_max = max |engine − peer| / max |peer|

Two rows per stage: "end to end" (each side fed by its own previous stage) and "isolated" (the
peer's stage fed with the engine's input to it, so the row shows that stage's own error, not what
it inherited). Token ids must be identical.

    fidelity.py --model DIR [--engine target/release/worldtokens] [--out DIR] [--json FILE]
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import torch  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

import wtpeer  # noqa: E402

STAGES = ["vision.pixel_values", "vlm.features", "adapter.world_tokens", "actions.normalized", "actions"]


def lavapipe_env():
    env = dict(os.environ)
    if "VK_ICD_FILENAMES" not in env:
        icds = sorted(pathlib.Path("/usr/share/vulkan/icd.d").glob("lvp_icd.*.json"))
        if icds:
            env.setdefault("WGPU_BACKEND", "vulkan")
            env["VK_ICD_FILENAMES"] = str(icds[0])
            env.setdefault("XDG_RUNTIME_DIR", "/tmp")
    return env


def mem_available_kib():
    for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1])
    return None


def watch(proc, min_free_gib):
    """Wait for the engine; stop it (this process only) if the machine's available memory falls
    below min_free_gib: at full size in f32 lavapipe holds the weights twice (staging and buffers)
    until the first submit, about 20 GB. Returns the engine's peak RSS in GiB."""
    import threading

    peak = [0]

    def loop():
        status = pathlib.Path(f"/proc/{proc.pid}/status")
        while proc.poll() is None:
            try:
                rss = int(next(ln for ln in status.read_text().splitlines() if ln.startswith("VmRSS")).split()[1])
                peak[0] = max(peak[0], rss)
            except (OSError, StopIteration, ValueError):
                pass
            avail = mem_available_kib()
            if avail is not None and avail < min_free_gib * 2**20:
                print(f"fidelity: only {avail / 2**20:.1f} GiB available; stopping the engine", file=sys.stderr)
                proc.kill()
            time.sleep(0.5)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    proc.wait()
    th.join()
    return peak[0] / 2**20


def rel(engine, peer):
    e, p = engine.double().flatten(), peer.double().flatten()
    if e.shape != p.shape:
        return dict(shape_engine=list(engine.shape), shape_peer=list(peer.shape), error="shape mismatch")
    d = (e - p).abs().max().item()
    rms = p.pow(2).mean().sqrt().item()
    mx = p.abs().max().item()
    return dict(shape=list(peer.shape), max_abs=d, rel_rms=d / rms if rms else float("inf"),
                rel_max=d / mx if mx else float("inf"), peer_rms=rms, peer_max=mx)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--engine", default=str(wtpeer.ROOT / "target" / "release" / "worldtokens"))
    ap.add_argument("--engine-dtype", default="f32", help="the engine's weight storage dtype (f32 for fidelity)")
    ap.add_argument("--out", default=None, help="folder for noise.safetensors and both dumps (default: a temp dir)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--min-free-gib", type=float, default=1.5,
                    help="stop the engine if the machine's available memory falls below this")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    import tempfile

    out = pathlib.Path(args.out or tempfile.mkdtemp(prefix="wt-fidelity-"))
    out.mkdir(parents=True, exist_ok=True)
    pkg = wtpeer.Package(args.model)
    hc = pkg.head_cfg()
    g = torch.Generator().manual_seed(args.seed)
    noise = torch.randn(hc["horizon"], hc["action_dim"], generator=g)
    save_file({"noise": noise.contiguous()}, str(out / "noise.safetensors"))
    state = None
    if hc["state_dim"]:
        state = torch.linspace(-0.5, 0.5, hc["state_dim"])
    images = [str(p) for p in wtpeer.SAMPLE_VIEWS]
    instruction = wtpeer.sample_instruction()

    # 1. The engine (its own process, finished before the peer loads: both fit in memory one at a time).
    edump = out / "engine.safetensors"
    edump.unlink(missing_ok=True)
    cmd = [args.engine, "act", "--model", str(pkg.path), "--instruction", instruction, "--dtype", args.engine_dtype,
           "--noise", str(out / "noise.safetensors"), "--dump", str(edump), "--json"]
    for im in images:
        cmd += ["--image", im]
    if state is not None:
        cmd.append("--state=" + ",".join(repr(float(v)) for v in state.tolist()))
    print("engine:", " ".join(cmd), file=sys.stderr, flush=True)
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, env=lavapipe_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = watch(proc, args.min_free_gib)
    stdout, stderr = proc.communicate()
    engine_s = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"worldtokens act failed ({proc.returncode}):\n{stderr}")
    engine_json = json.loads(stdout)
    eng = load_file(str(edump))

    # 2. The peer in f32 on the CPU.
    print("peer: loading", file=sys.stderr, flush=True)
    t = time.perf_counter()
    policy = wtpeer.PeerPolicy(str(pkg.path), device="cpu", dtype="f32")
    policy.setup()
    views = policy.views(images)
    res = policy.step(views, instruction, state=state, noise=noise, capture=True)
    peer_s = time.perf_counter() - t
    save_file({k: v.contiguous() for k, v in res.items()}, str(out / "peer.safetensors"))

    ids_equal = torch.equal(eng["vlm.input_ids"].long(), res["vlm.input_ids"].long())
    rows = {}
    for s in STAGES:
        if s in eng and s in res:
            rows[s] = {"end_to_end": rel(eng[s], res[s])}
    # Isolated: the peer's stage on the engine's input to it.
    with torch.inference_mode():
        if policy.adapter is not None and "adapter.world_tokens" in eng:
            w = wtpeer.adapter_forward(policy.adapter, eng["vlm.features"])
            rows["adapter.world_tokens"]["isolated"] = rel(eng["adapter.world_tokens"], w)
            enc = eng["adapter.world_tokens"]
        else:
            enc = eng["vlm.features"]
        x = policy.head.sample(enc, noise, state)
        rows["actions.normalized"]["isolated"] = rel(eng["actions.normalized"], x)
        rows["actions"]["isolated"] = rel(eng["actions"], policy.unnormalize(x))
        if pkg.vlm_features == "last_prenorm":
            # The VLM fed with the engine's pixel values (isolates the vision tower + LM from preprocessing).
            f = policy.vlm(eng["vlm.input_ids"].long()[None], eng["vision.pixel_values"], res_grid(policy, views))
            rows["vlm.features"]["isolated"] = rel(eng["vlm.features"], f)

    import transformers

    result = {
        "model": str(pkg.path), "random_weights": pkg.random_weights, "engine_dtype": args.engine_dtype,
        "peer_dtype": "f32", "instruction": instruction, "images": images,
        "state": None if state is None else state.tolist(), "noise_seed": args.seed,
        "input_ids_equal": ids_equal, "prompt_tokens": int(res["vlm.input_ids"].numel()),
        "stages": rows,
        "engine_act_timing_ms": engine_json.get("timing_ms"), "engine_process_s": engine_s,
        "engine_peak_rss_gib": peak, "peer_process_s": peer_s, "peer_peak_rss_gib": peer_rss_gib(),
        "versions": {"torch": torch.__version__, "transformers": transformers.__version__},
        "peer_device": wtpeer.describe_device(torch.device("cpu"))["device"],
    }
    print(f"fidelity — {pkg.path} (engine {args.engine_dtype} on lavapipe vs PyTorch f32 CPU, "
          f"transformers {transformers.__version__})")
    print(f"input_ids identical: {ids_equal} ({result['prompt_tokens']} tokens)")
    print(f"{'stage':<22} {'shape':<14} {'rel_rms e2e':>12} {'rel_max e2e':>12} {'rel_rms iso':>12} {'rel_max iso':>12}")
    for s, r in rows.items():
        e2e, iso = r["end_to_end"], r.get("isolated")
        fmt = lambda d, k: f"{d[k]:>12.2e}" if d and k in d else f"{'—':>12}"  # noqa: E731
        print(f"{s:<22} {'x'.join(map(str, e2e.get('shape', []))):<14} {fmt(e2e, 'rel_rms')} {fmt(e2e, 'rel_max')} "
              f"{fmt(iso, 'rel_rms')} {fmt(iso, 'rel_max')}")
    print(f"engine: {engine_s:.0f} s in all (peak RSS {peak:.1f} GiB); peer: {peer_s:.0f} s "
          f"(peak RSS {result['peer_peak_rss_gib']:.1f} GiB)")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=2))
    if not ids_equal:
        sys.exit("input_ids differ")


def peer_rss_gib():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def res_grid(policy, views):
    _, grid, _ = policy.preprocess(views)
    return grid


if __name__ == "__main__":
    main()
