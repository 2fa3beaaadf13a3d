#!/usr/bin/env python3
"""The PyTorch peer of `worldtokens`: the same policy package, in PyTorch (benches/peer/README.md).

    peer.py bench   --model DIR [--device cpu|cuda] [--dtype bf16|f32] [--compile] [--batch B] [--iters N] [--json]
    peer.py act     --model DIR --image A.png --image B.png [--instruction …] [--state=…] [--noise F] [--dump F] [--json]
    peer.py kernels [--device cpu|cuda] [--dtype bf16,f32] [--iters N] [--json]
    peer.py check   --model DIR      (the peer's adapter/head against the reference classes, and what
                                      the installed transformers' hidden_states[-1] is)

`bench --json` prints the fields of `worldtokens bench --json` (docs/CLI.md), plus `device` and `peer`;
`kernels --json` those of `worldtokens kernels --json`; `act --dump` the keys of `worldtokens act --dump`.
"""

import argparse
import json
import math
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

import wtpeer  # noqa: E402


def finite(v):
    """JSON as the engine writes it: non-finite numbers become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    return v


def emit(obj):
    print(json.dumps(finite(obj), indent=2, allow_nan=False))


def parse_size(s):
    w, h = s.lower().split("x")
    return int(w), int(h)


def init_device(args):
    t = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda":
        torch.cuda.init()
        torch.backends.cuda.matmul.allow_tf32 = False  # f32 means f32, as in the engine
        torch.backends.cudnn.allow_tf32 = False
    torch.zeros(1, device=dev).sum().item()
    return dev, (time.perf_counter() - t) * 1e3


def compile_mode(args, dev):
    if not args.compile:
        return None
    if args.compile_mode:
        return args.compile_mode
    # CUDA graphs on CUDA; inductor's default mode on the CPU (CUDA graphs do not apply there).
    return "reduce-overhead" if dev.type == "cuda" else "default"


def peer_fields(args, dev, policy, mode, split_source):
    import transformers

    return {
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "python": sys.version.split()[0],
        "compile": mode,
        "attn_implementation": "sdpa",
        "inference_mode": True,
        "threads": torch.get_num_threads(),
        "split_timing": split_source,
        "vlm_features": policy.pkg.vlm_features,
        "prompt_padding": "none (the prompt's own length; the engine pads to its compiled maximum and masks)",
    }


def cmd_bench(args):
    dev, device_ms = init_device(args)
    info = wtpeer.describe_device(dev)
    t = time.perf_counter()
    size = list(args.image_size)
    policy = wtpeer.PeerPolicy(args.model, device=dev, dtype=args.dtype,
                               cache_conditioning=not args.no_cache_conditioning, image_size=size)
    if args.steps:
        policy.head = wtpeer.Head(policy.expert, args.steps, cache=not args.no_cache_conditioning)
        policy.head_fn = policy.head.sample
    sync(dev)
    load_ms = (time.perf_counter() - t) * 1e3
    weight_bytes, read_ms = wtpeer.read_through(policy.pkg.weight_files())
    mode = compile_mode(args, dev)
    t = time.perf_counter()
    policy.setup(compile_mode=mode)
    sync(dev)
    compile_ms = (time.perf_counter() - t) * 1e3
    # The protocol's views: the bundled samples, each resized to the benchmark's size with Pillow
    # bicubic (what `worldtokens bench` does), already on the device.
    samples = wtpeer.SAMPLE_VIEWS
    views = policy.views([samples[i % len(samples)] for i in range(args.views)], size=size)
    instruction = wtpeer.sample_instruction()
    state = policy.default_state()
    gen = torch.Generator(device=dev).manual_seed(0)

    # One load, then each batch size in turn (a list of sizes gives a JSON list of results).
    def measure(batch):
        def one():
            timer = wtpeer.Timer(dev)
            t0 = time.perf_counter()
            if batch == 1:
                policy.step(views, instruction, state=state, noise=policy.noise(gen), timer=timer)
            else:
                noises = torch.stack([policy.noise(gen) for _ in range(batch)])
                policy.step_batch(views, instruction, noises, state=state, timer=timer)
            total = (time.perf_counter() - t0) * 1e3  # the actions are on the host: synchronized
            return total, timer.spans_ms()

        # A batched forward must give each row what it gives alone: the last row against a single
        # step with the same noise (max |diff| / max |action|; dtype rounding, reordered by the batch).
        batch_check = None
        if batch > 1:
            noises = torch.stack([policy.noise(gen) for _ in range(batch)])
            rows = policy.step_batch(views, instruction, noises, state=state)
            alone = policy.step(views, instruction, state=state, noise=noises[-1])["actions"]
            batch_check = float((rows[-1] - alone).abs().max() / alone.abs().max().clamp_min(1e-30))

        first_ms, _ = one()
        for i in range(args.warmup):
            one()
            progress(f"warm-up {i + 1}/{args.warmup}")
        totals, spans = [], {}
        for i in range(args.iters):
            total, s = one()
            totals.append(total)
            for k, v in s.items():
                spans.setdefault(k, []).append(v)
            progress(f"timed {i + 1}/{args.iters}: {total:.1f} ms")
        srt = sorted(totals)
        med = wtpeer.quantile(srt, 0.5)
        split = {k: wtpeer.quantile(sorted(spans[k]), 0.5) for k in ("vlm", "adapter", "head")}
        if policy.adapter is None:
            split.pop("adapter")
        split_source = "CUDA events" if dev.type == "cuda" else "synchronized host timers"
        h = policy.head_cfg
        out = {
            "model": str(args.model),
            "random_weights": policy.pkg.random_weights,
            "architecture": {"world_tokens": "WorldTokens", "qwen_gr00t": "QwenGr00t"}[policy.pkg.architecture],
            "adapter": info["adapter"],
            "backend": info["backend"],
            "device_type": info["device_type"],
            "driver": info["driver"],
            "dtype": args.dtype,
            "views": args.views,
            "image_size": size,
            "steps": policy.head.steps,
            "action_horizon": h["horizon"],
            "action_dim": h["action_dim"],
            "cache_conditioning": not args.no_cache_conditioning,
            "warmup": args.warmup,
            "iters": args.iters,
            "cold_start_ms": {
                "device": device_ms, "load": load_ms, "compile": compile_ms, "first_step": first_ms,
                "total": device_ms + load_ms + compile_ms + first_ms, "read_weights": read_ms,
            },
            "weight_file_bytes": weight_bytes,
            "batch": batch,
            "step_ms": {"median": med, "p10": wtpeer.quantile(srt, 0.1), "p90": wtpeer.quantile(srt, 0.9),
                        "max": srt[-1], "samples": totals},
            "gpu_split_ms": split,
            "actions_per_second": batch * h["horizon"] / (med / 1e3),
            "chunks_per_second": batch * 1e3 / med,
            # Peer-only fields.
            "device": info["device"],
            # The engine's `host_ms.prepare` counterpart: image processor + prompt + input tensors.
            "host_ms": {"prepare": wtpeer.quantile(sorted(spans["preprocess"]), 0.5)},
            "peer": peer_fields(args, dev, policy, mode, split_source),
        }
        if batch_check is not None:
            out["peer"]["batch_row_vs_alone"] = batch_check
        if args.json:
            return out
        print(f"peer bench — {args.model}{' (RANDOM weights)' if out['random_weights'] else ''}")
        print(f"device       {info['device']}; {info['driver']}")
        print(f"protocol     {args.views} view(s) {size[0]}×{size[1]}, batch {batch}, {h['horizon']} actions × {h['action_dim']}, "
              f"{policy.head.steps} Euler steps, {args.dtype}, conditioning "
              f"{'recomputed every step' if args.no_cache_conditioning else 'cached'}, compile {mode}")
        print(f"cold start   device {device_ms:.0f} ms, load {load_ms:.0f} ms, setup {compile_ms:.0f} ms, "
              f"first step {first_ms:.0f} ms")
        print(f"steady state median {med:.1f} ms  p10 {out['step_ms']['p10']:.1f}  p90 {out['step_ms']['p90']:.1f}  "
              f"max {srt[-1]:.1f}  ({args.iters} iterations after {args.warmup} warm-up)")
        print(f"split ({split_source})  " + ", ".join(f"{k} {v:.1f} ms" for k, v in split.items())
              + f"; prepare inputs {out['host_ms']['prepare']:.1f} ms")
        print(f"throughput   {out['actions_per_second']:.1f} actions/s ({out['chunks_per_second']:.2f} chunks/s)")
        if batch_check is not None:
            print(f"batch check  last row vs the same observation alone: {batch_check:.2e} of max |action|")
        return out

    results = [measure(b) for b in args.batch]
    if args.json:
        emit(results[0] if len(results) == 1 else results)


def progress(msg):
    print(f"peer: {msg}", file=sys.stderr, flush=True)


def sync(dev):
    wtpeer.sync(dev)


def cmd_act(args):
    from safetensors.torch import load_file, save_file

    dev, _ = init_device(args)
    if args.dump and pathlib.Path(args.dump).exists():
        raise SystemExit(f"--dump {args.dump} already exists; act never overwrites")
    policy = wtpeer.PeerPolicy(args.model, device=dev, dtype=args.dtype,
                               cache_conditioning=not args.no_cache_conditioning)
    policy.setup(compile_mode=compile_mode(args, dev))
    images = args.image or [str(p) for p in wtpeer.SAMPLE_VIEWS]
    views = policy.views(images)
    state = None
    if args.state is not None:
        state = torch.tensor([float(v) for v in args.state.split(",")], dtype=policy.dtype, device=dev)
    noise = None
    if args.noise:
        noise = load_file(args.noise)["noise"].to(dev)
    elif args.seed is not None:
        noise = policy.noise(torch.Generator(device=dev).manual_seed(args.seed))
    timer = wtpeer.Timer(dev)
    t0 = time.perf_counter()
    out = policy.step(views, args.instruction, state=state, noise=noise, timer=timer, capture=bool(args.dump))
    total = (time.perf_counter() - t0) * 1e3
    if args.dump:
        save_file({k: v.contiguous() for k, v in out.items()}, args.dump)
    rows = out["actions"].tolist()
    spans = timer.spans_ms()
    if args.json:
        emit({"actions": rows, "timing_ms": {"total": total, **{k: spans[k] for k in spans if k != "begin"}}})
    else:
        print(f"device: {wtpeer.describe_device(dev)['device']}")
        for r in rows:
            print("  " + " ".join(f"{v:>9.4f}" for v in r))
        print(f"step: {total:.1f} ms (" + ", ".join(f"{k} {v:.1f} ms" for k, v in spans.items()) + ")")


def time_ms(fn, dev, iters, warmup=2):
    """Median ms of fn() over iters runs: CUDA events on a GPU, perf_counter on the CPU."""
    for _ in range(warmup):
        fn()
    sync(dev)
    times = []
    for _ in range(iters):
        if dev.type == "cuda":
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            b.synchronize()
            times.append(a.elapsed_time(b))
        else:
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1e3)
    return wtpeer.quantile(sorted(times), 0.5)


FEW_ROWS = 64  # `worldtokens kernels` reports weight GB/s at or below this many rows


def attention_flops(c):
    """As `worldtokens kernels`: 2·2·head_dim per (query, head, attended key); segments see their
    own keys, causal row i sees min(i + 1, Skv) keys."""
    if c["causal"]:
        pairs = sum(min(i, c["skv"]) for i in range(1, c["sq"] + 1))
    elif c["segment"]:
        pairs = c["sq"] * c["segment"]
    else:
        pairs = c["sq"] * c["skv"]
    return 4.0 * pairs * c["head_dim"] * c["heads"]


def cmd_kernels(args):
    dev, _ = init_device(args)
    info = wtpeer.describe_device(dev)
    gemm_shapes, attn_cases = wtpeer.policy_shapes()
    timing = "CUDA events" if dev.type == "cuda" else "CPU wall-clock"
    g = torch.Generator(device=dev).manual_seed(0)
    say = (lambda s: print(s, file=sys.stderr)) if args.json else print
    say(f"device: {info['device']}; {info['driver']}; timing: {timing}")
    gemms, attns = [], []
    dtypes = args.dtype.split(",")
    with torch.inference_mode():
        for label, m, k, n in gemm_shapes:
            for name in dtypes:
                dt = wtpeer.DTYPES[name]
                x = torch.randn(m, k, generator=g, device=dev).to(dt)
                w = (torch.randn(n, k, generator=g, device=dev) / k ** 0.5).to(dt)
                b = torch.randn(n, generator=g, device=dev).to(dt)
                ms = time_ms(lambda: F.linear(x, w, b), dev, args.iters)
                gf = 2.0 * m * k * n / (ms * 1e6)
                row = dict(label=label, m=m, k=k, n=n, dtype=name, median_ms=ms, gflops=gf)
                bw = ""
                if m <= FEW_ROWS:  # as `worldtokens kernels`: weight bytes per ms for the few-row shapes
                    row["weight_gbps"] = n * k * w.element_size() / (ms * 1e6)
                    bw = f"  {row['weight_gbps']:>7.2f} GB/s of weights"
                row.update(timing=timing, op="F.linear(x, W, b), W (N, K)")
                say(f"gemm {label:<16} {m:>4}x{k:<5}x{n:<5} {name:<4} {ms:>9.3f} ms  {gf:>8.1f} GFLOPS{bw}")
                gemms.append(row)
        for c in attn_cases:
            for name in dtypes:
                dt = wtpeer.DTYPES[name]
                hd, h, hkv = c["head_dim"], c["heads"], c["kv_heads"]
                if c["segment"]:
                    nseg, sq, skv = c["sq"] // c["segment"], c["segment"], c["segment"]
                else:
                    nseg, sq, skv = 1, c["sq"], c["skv"]
                q = torch.randn(nseg, h, sq, hd, generator=g, device=dev).to(dt)
                k = torch.randn(nseg, hkv, skv, hd, generator=g, device=dev).to(dt)
                v = torch.randn(nseg, hkv, skv, hd, generator=g, device=dev).to(dt)
                gqa = {"enable_gqa": True} if hkv != h else {}
                ms = time_ms(lambda: F.scaled_dot_product_attention(q, k, v, is_causal=c["causal"], **gqa), dev,
                             args.iters)
                fl = attention_flops(c)
                gf = fl / (ms * 1e6)
                say(f"attention {c['label']:<24} {name:<4} {ms:>9.3f} ms  {gf:>8.1f} GFLOPS")
                attns.append(dict(label=c["label"], sq=c["sq"], skv=c["skv"], heads=h, kv_heads=hkv, head_dim=hd,
                                  causal=c["causal"], segment=c["segment"], flops=fl, median_ms=ms, gflops=gf,
                                  timing=timing, dtype=name,
                                  op=f"F.scaled_dot_product_attention over {nseg} segment(s)"
                                     + (", causal" if c["causal"] else "") + (", GQA" if gqa else "")))
    if args.json:
        emit({"adapter": info["adapter"], "device": info["device"], "device_type": info["device_type"],
              "backend": info["backend"], "driver": info["driver"], "gemm": gemms, "attention": attns})


def cmd_check(args):
    dev, _ = init_device(args)
    policy = wtpeer.PeerPolicy(args.model, device=dev, dtype=args.dtype)
    policy.setup()
    views = policy.views([str(p) for p in wtpeer.SAMPLE_VIEWS])
    with torch.inference_mode():
        pv, grid, pads = policy.preprocess(views)
        ids = torch.tensor([policy.prompt.ids(wtpeer.sample_instruction(), pads)], device=dev)
        feats = policy.vlm(ids, pv.to(policy.dtype), grid)
    noise = torch.randn(policy.head_cfg["horizon"], policy.head_cfg["action_dim"],
                        generator=torch.Generator().manual_seed(1))
    state = torch.randn(policy.head_cfg["state_dim"]) if policy.head_cfg["state_dim"] else None
    out = {"transformers": __import__("transformers").__version__, "torch": torch.__version__,
           "peer_vs_reference": wtpeer.check_against_reference(policy, feats, noise, state)}
    if policy.pkg.vlm_features == "last_prenorm":
        out["hidden_states"] = wtpeer.hidden_state_semantics(policy.cg, policy.vlm, ids, pv.to(policy.dtype), grid)
    emit(out)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    def common(sp, dtype_default="bf16"):
        sp.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
        sp.add_argument("--dtype", default=dtype_default)
        sp.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
        sp.add_argument("--json", action="store_true")

    def model(sp):
        sp.add_argument("--model", required=True, help="a source package folder (worldtokens synth --out DIR)")
        sp.add_argument("--compile", action="store_true",
                        help="torch.compile the vision tower, language model, adapter and head")
        sp.add_argument("--compile-mode", default=None,
                        help='override: default, reduce-overhead (CUDA graphs; the default on CUDA), max-autotune…')
        sp.add_argument("--no-cache-conditioning", action="store_true",
                        help="recompute timestep embeddings, AdaLN modulations and encoder K/V every flow step")

    b = sub.add_parser("bench", help="per-chunk latency by the paper's protocol")
    common(b)
    model(b)
    b.add_argument("--views", type=int, default=2)
    b.add_argument("--image-size", type=parse_size, default=(224, 224))
    b.add_argument("--steps", type=int, default=None)
    b.add_argument("--iters", type=int, default=10)
    b.add_argument("--warmup", type=int, default=2)
    b.add_argument("--batch", type=lambda v: [int(x) for x in v.split(",")], default=[1],
                   help="observations per forward (the same one, each row its own noise), as `worldtokens bench "
                        "--batch`; a list (2,4,8) measures each after one load and prints a JSON list")
    b.set_defaults(fn=cmd_bench)

    a = sub.add_parser("act", help="one control step")
    common(a, dtype_default="f32")
    model(a)
    a.add_argument("--image", action="append")
    a.add_argument("--instruction", default=wtpeer.sample_instruction())
    a.add_argument("--state", default=None)
    a.add_argument("--noise", default=None, help="safetensors file with `noise` (H × A, f32)")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--dump", default=None)
    a.set_defaults(fn=cmd_act)

    k = sub.add_parser("kernels", help="GEMM and attention at models/src/tools/shapes.rs's shapes")
    common(k, dtype_default="bf16,f32")
    k.add_argument("--iters", type=int, default=5)
    k.set_defaults(fn=cmd_kernels)

    c = sub.add_parser("check", help="peer adapter/head vs reference classes; hidden_states semantics")
    common(c, dtype_default="f32")
    c.add_argument("--model", required=True)
    c.set_defaults(fn=cmd_check)

    args = p.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
