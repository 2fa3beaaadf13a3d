#!/usr/bin/env python3
"""One table from two benchmark JSON files: `worldtokens bench --json` and `peer.py bench --json`
(same field names), stage by stage; or, with --kernels, `worldtokens kernels --json` against
`peer.py kernels --json`. Standard library only.

    compare.py ENGINE_BENCH.json PEER_BENCH.json [--markdown]
    compare.py --kernels ENGINE_KERNELS.json PEER_KERNELS.json [--markdown]

The two files may come in either order (the peer's has a `peer` or `device` field). The ratio is
engine ms / peer ms: above 1 the engine is slower.
"""

import argparse
import json
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


def is_peer(d):
    return "peer" in d or "device" in d


def order(a, b, pa, pb):
    if is_peer(a) and not is_peer(b):
        return b, a, pb, pa
    return a, b, pa, pb


def fmt_ms(v):
    if not isinstance(v, (int, float)):
        return "—"
    if v >= 10000:
        return f"{v / 1000:.1f} s"
    if v >= 100:
        return f"{v:.0f} ms"
    if v >= 1:
        return f"{v:.1f} ms"
    return f"{v:.3f} ms"


def ratio(e, p):
    if isinstance(e, (int, float)) and isinstance(p, (int, float)) and p > 0:
        return f"{e / p:.2f}×"
    return "—"


class Table:
    def __init__(self, header, markdown):
        self.header, self.rows, self.md = header, [], markdown

    def add(self, *cells):
        self.rows.append([str(c) for c in cells])

    def print(self):
        if self.md:
            print("| " + " | ".join(self.header) + " |")
            print("|" + "|".join("---" for _ in self.header) + "|")
            for r in self.rows:
                print("| " + " | ".join(r) + " |")
            return
        w = [max(len(h), *(len(r[i]) for r in self.rows)) if self.rows else len(h) for i, h in enumerate(self.header)]
        line = lambda cells: "  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(cells))  # noqa: E731
        print(line(self.header))
        print("  ".join("-" * x for x in w))
        for r in self.rows:
            print(line(r))


def describe(d):
    dev = d.get("device") or f"{d.get('adapter')} ({d.get('backend')}, {d.get('device_type')})"
    return dev


def same_device(e, p):
    et, pt = e.get("device_type"), p.get("device_type")
    if et == "Cpu" and pt == "Cpu":
        return "yes: both on the CPU (lavapipe is a CPU rasterizer; assumed the same machine)"
    if et == "Cpu" or pt == "Cpu":
        return "NO: one ran on the CPU, the other on a GPU"
    norm = lambda s: " ".join((s or "").lower().replace("nvidia", "").split())  # noqa: E731
    if norm(e.get("adapter")) and norm(e.get("adapter")) == norm(p.get("adapter")):
        return f"yes: {p.get('adapter')}"
    return f"unclear: engine adapter `{e.get('adapter')}`, peer `{p.get('adapter')}`"


def bench(e, p, md):
    print(f"engine : {describe(e)}; driver {e.get('driver')}; weights {e.get('dtype')}")
    print(f"peer   : {describe(p)}; {p.get('driver')}; dtype {p.get('dtype')}; "
          f"compile {p.get('peer', {}).get('compile')}")
    print(f"same device: {same_device(e, p)}")
    diffs = [k for k in ("model", "views", "image_size", "steps", "action_horizon", "action_dim", "cache_conditioning",
                         "architecture") if e.get(k) != p.get(k)]
    if diffs:
        print("protocol differs in: " + ", ".join(f"{k} (engine {e.get(k)}, peer {p.get(k)})" for k in diffs))
    else:
        print(f"protocol: {e.get('model')}, {e.get('views')} views {e.get('image_size')}, {e.get('action_horizon')} actions, "
              f"{e.get('steps')} steps, conditioning {'cached' if e.get('cache_conditioning') else 'recomputed'}; "
              f"iters engine {e.get('iters')} / peer {p.get('iters')}")
    t = Table(["stage", "engine", "peer", "engine / peer"], md)
    es, ps = e.get("step_ms", {}), p.get("step_ms", {})
    for k in ("median", "p10", "p90", "max"):
        t.add(f"step {k}", fmt_ms(es.get(k)), fmt_ms(ps.get(k)), ratio(es.get(k), ps.get(k)))
    eg, pg = e.get("gpu_split_ms"), p.get("gpu_split_ms")
    for k in ("vlm", "adapter", "head"):
        ev = eg.get(k) if isinstance(eg, dict) else None
        pv = pg.get(k) if isinstance(pg, dict) else None
        if ev is None and pv is None:
            continue
        t.add(f"{k} (split)", fmt_ms(ev), fmt_ms(pv), ratio(ev, pv))
    eh, ph = e.get("host_ms") or {}, p.get("host_ms") or {}
    if "prepare" in eh or "prepare" in ph:
        t.add("prepare inputs (host)", fmt_ms(eh.get("prepare")), fmt_ms(ph.get("prepare")),
              ratio(eh.get("prepare"), ph.get("prepare")))
    ec, pc = e.get("cold_start_ms", {}), p.get("cold_start_ms", {})
    for k in ("load", "compile", "first_step", "total"):
        t.add(f"cold {k}", fmt_ms(ec.get(k)), fmt_ms(pc.get(k)), ratio(ec.get(k), pc.get(k)))
    t.add("actions / s", f"{e.get('actions_per_second', 0):.3g}", f"{p.get('actions_per_second', 0):.3g}", "")
    t.print()
    src_e = "GPU timestamps" if isinstance(eg, dict) else str(eg)
    print(f"split timing: engine {src_e}; peer {p.get('peer', {}).get('split_timing', '?')}")


def kernels(e, p, md):
    print(f"engine : {e.get('adapter')}")
    print(f"peer   : {p.get('device') or p.get('adapter')}")
    # `worldtokens kernels` describes its adapter in one string: "NAME (Backend, DeviceType, driver …)".
    ad = e.get("adapter") or ""
    etype = e.get("device_type") or ("Cpu" if ", Cpu" in ad or "llvmpipe" in ad else "Gpu")
    print(f"same device: {same_device({'device_type': etype, 'adapter': ad.split(' (')[0]}, p)}")
    pg = {(g["label"], g["dtype"]): g for g in p.get("gemm", [])}
    t = Table(["GEMM", "M×K×N", "dtype", "engine", "peer", "engine / peer", "engine GFLOPS", "peer GFLOPS"], md)
    for g in e.get("gemm", []):
        q = pg.get((g["label"], g["dtype"]))
        t.add(g["label"], f"{g['m']}×{g['k']}×{g['n']}", g["dtype"], fmt_ms(g["median_ms"]),
              fmt_ms(q["median_ms"]) if q else "—", ratio(g["median_ms"], q["median_ms"]) if q else "—",
              f"{g['gflops']:.1f}", f"{q['gflops']:.1f}" if q else "—")
    t.print()
    print()
    pa = {}
    for a in p.get("attention", []):
        pa.setdefault(a["label"], {})[a.get("dtype", "f32")] = a
    t = Table(["attention", "engine (f32)", "peer f32", "engine / peer f32", "peer bf16", "engine GFLOPS",
               "peer f32 GFLOPS"], md)
    for a in e.get("attention", []):
        q = pa.get(a["label"], {})
        f32, bf16 = q.get("f32"), q.get("bf16")
        t.add(a["label"], fmt_ms(a["median_ms"]), fmt_ms(f32["median_ms"]) if f32 else "—",
              ratio(a["median_ms"], f32["median_ms"]) if f32 else "—", fmt_ms(bf16["median_ms"]) if bf16 else "—",
              f"{a['gflops']:.1f}" if "gflops" in a else "—", f"{f32['gflops']:.1f}" if f32 else "—")
    t.print()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kernels", action="store_true", help="the two files are kernels JSONs")
    ap.add_argument("--markdown", action="store_true", help="print Markdown tables")
    ap.add_argument("a")
    ap.add_argument("b")
    args = ap.parse_args()
    a, b = load(args.a), load(args.b)
    e, p, _, _ = order(a, b, args.a, args.b)
    if args.kernels:
        kernels(e, p, args.markdown)
    else:
        bench(e, p, args.markdown)


if __name__ == "__main__":
    sys.exit(main())
