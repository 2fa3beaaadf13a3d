#!/usr/bin/env python3
"""Fidelity, memory and speed of the quantized weight formats against bf16, on one preset.

For a plain random-weight package and a heavy-tailed one (`synth --outliers`: 0.5% of every
matrix's input channels x20), converts bf16, int8, int4-g128, int4-g64 and int4-g128 with a bf16
action expert (`--keep 'action_model.*'`), runs one `act --dump` per file on the same views, state
and noise, and reports the VLM features, world tokens and actions as errors relative to the bf16
result's RMS (max |d| / RMS, and RMS(d) / RMS). Then the file size and GPU bytes (`inspect
--json`) and, unless --no-bench, the median control-step latency (`bench --json`) of each file.

Standard library only. Usage (from the repository root, after `cargo build --release`):

    python3 benches/quantization.py --preset small [--work DIR] [--no-bench] [--iters 5] [--floor]
        [--tails plain,outliers] [--variants int8,int4-g128,...]

--floor adds bf16 against f32 weights (that row is relative to the f32 result's RMS).

Prints Markdown tables (docs/BENCHMARKS.md, "Quantized weights").
"""

import argparse
import array
import json
import math
import os
import struct
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VIEWS = [os.path.join(ROOT, "models/assets/primary_224x224.png"), os.path.join(ROOT, "models/assets/wrist_300x200.png")]
VARIANTS = [
    ("bf16", []),
    ("int8", ["--quantize", "int8"]),
    ("int4-g128", ["--quantize", "int4", "--group", "128"]),
    ("int4-g64", ["--quantize", "int4", "--group", "64"]),
    ("int4-g128 + bf16 DiT", ["--quantize", "int4", "--group", "128", "--keep", "action_model.*"]),
]
OUTPUTS = [("vlm.features", "VLM features"), ("adapter.world_tokens", "world tokens"), ("actions.normalized", "actions")]


def run(cmd, **kw):
    print("$", " ".join(cmd), file=sys.stderr)
    return subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True, **kw).stdout


def act_command(w, preset, model, dump):
    """One `act --dump` on the bundled views, a fixed instruction, state and seed (the same noise)."""
    # `full` (DiT-B as the paper deploys it) has no state encoder; small and tiny a 7-D one.
    state = [] if preset == "full" else ["--state", "0.1,0.2,0.3,0,0,0,1"]
    return [w, "act", "--model", model, "--image", VIEWS[0], "--image", VIEWS[1], "--instruction",
            "put the bowl on the plate", "--seed", "7", "--dump", dump] + state


def read_f32(path):
    """The F32 tensors of a safetensors file, as flat arrays."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, t in header.items():
        if name == "__metadata__" or t["dtype"] != "F32":
            continue
        a, b = t["data_offsets"]
        values = array.array("f")
        values.frombytes(data[a:b])
        out[name] = values
    return out


def errors(got, want):
    rms = math.sqrt(sum(w * w for w in want) / len(want))
    d = [g - w for g, w in zip(got, want)]
    return max(abs(x) for x in d) / rms, math.sqrt(sum(x * x for x in d) / len(d)) / rms


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--work", help="folder for the packages (default: a temporary one, kept)")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target/release/worldtokens"))
    ap.add_argument("--no-bench", action="store_true")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--tails", default="plain,outliers", help="which packages: plain, outliers or both")
    ap.add_argument("--variants", help="comma-separated subset of the formats (bf16 is always run)")
    ap.add_argument("--floor", action="store_true",
                    help="also bf16 against f32 weights (a package synthesized in f32, same seed): the error "
                         "bf16's own rounding causes, for scale")
    a = ap.parse_args()
    work = a.work or tempfile.mkdtemp(prefix="wt-quant-")
    os.makedirs(work, exist_ok=True)
    w = a.bin
    global VARIANTS
    if a.variants:
        keep = {"bf16"} | set(a.variants.split(","))
        VARIANTS = [v for v in VARIANTS if v[0] in keep]
    fidelity, memory, speed = [], [], []
    for tails in a.tails.split(","):
        src = os.path.join(work, f"{a.preset}-{tails}")
        if not os.path.exists(src):
            run([w, "synth", "--preset", a.preset, "--out", src] + (["--outliers"] if tails == "outliers" else []))
        dumps = {}
        for name, flags in VARIANTS:
            slug = name.replace(" ", "").replace("+", "-")
            f = os.path.join(work, f"{a.preset}-{tails}-{slug}.wt.safetensors")
            if not os.path.exists(f):
                run([w, "convert", src, "--out", f] + flags)
            dump = f + ".dump.safetensors"
            if not os.path.exists(dump):
                run(act_command(w, a.preset, f, dump))
            dumps[name] = read_f32(dump)
            if tails == a.tails.split(",")[0]:
                info = json.loads(run([w, "inspect", f, "--json"]))
                gpu = sum(p["gpu_bytes"] for p in info["parts"].values())
                memory.append((name, os.path.getsize(f), gpu, {k: p["gpu_bytes"] for k, p in info["parts"].items()}))
                if not a.no_bench:
                    b = json.loads(run([w, "bench", "--model", f, "--iters", str(a.iters), "--json"]))
                    speed.append((name, b))
        ref = dumps["bf16"]
        if a.floor and tails == "plain":
            f32_src = os.path.join(work, f"{a.preset}-plain-f32")
            if not os.path.exists(f32_src):
                run([w, "synth", "--preset", a.preset, "--out", f32_src, "--dtype", "f32"])
            floor = {}
            for dtype in ["f32", "bf16"]:
                dump = os.path.join(work, f"{a.preset}-plain-f32-as-{dtype}.dump.safetensors")
                if not os.path.exists(dump):
                    run(act_command(w, a.preset, f32_src, dump) + ["--dtype", dtype])
                floor[dtype] = read_f32(dump)
            fidelity.append([tails, "bf16 vs f32 (the floor)"] +
                            [errors(floor["bf16"][k], floor["f32"][k]) if k in floor["f32"] else None for k, _ in OUTPUTS])
        for name, _ in VARIANTS[1:]:
            row = [tails, name]
            for key, _ in OUTPUTS:
                row.append(errors(dumps[name][key], ref[key]) if key in ref else None)
            fidelity.append(row)
    print(f"\n### Fidelity ({a.preset}; error relative to the bf16 result's RMS: max |d| / RMS, RMS(d) / RMS)\n")
    print("| weights | format | " + " | ".join(label for _, label in OUTPUTS) + " |")
    print("|---|---|" + "---|" * len(OUTPUTS))
    for row in fidelity:
        cells = ["—" if e is None else f"{e[0]:.2e} / {e[1]:.2e}" for e in row[2:]]
        print(f"| {row[0]} | {row[1]} | " + " | ".join(cells) + " |")
    print(f"\n### Memory ({a.preset})\n")
    parts = list(memory[0][3].keys()) if memory else []
    print("| format | file MB | GPU MB | " + " | ".join(f"{p} MB" for p in parts) + " |")
    print("|---|---|---|" + "---|" * len(parts))
    for name, size, gpu, per in memory:
        print(f"| {name} | {size / 1e6:.1f} | {gpu / 1e6:.1f} | " + " | ".join(f"{per[p] / 1e6:.1f}" for p in parts) + " |")
    if speed:
        print(f"\n### Speed ({a.preset}; bench median per control step, {a.iters} iterations)\n")
        print("| format | median ms | vs bf16 |")
        print("|---|---|---|")
        base = None
        for name, b in speed:
            ms = b["step_ms"]["median"]
            base = base or ms
            print(f"| {name} | {ms:.1f} | {base / ms:.2f}× |")


if __name__ == "__main__":
    main()
