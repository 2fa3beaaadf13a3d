#!/usr/bin/env python3
"""A bounded load test of `worldtokens serve` on loopback through the real openpi client.

    serve_load.py --port 8000 [--clients 4] [--requests 10] [--json]

Each client opens its own connection and sends its requests back to back (the LIBERO keys, two
224×224 views, a 7-D state); every step queues on the server's one device (or shares a batched
step, under `serve --max-batch`). Reports per-request latency (p50, p99, max) as the client sees
it, the server's own infer_ms, the mean batch a request ran in, throughput, and errors.
Needs the packages of cli/tests/requirements-serve.txt.
"""

import argparse
import json
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy


def quantile(v, q):
    v = sorted(v)
    if not v:
        return float("nan")
    pos = q * (len(v) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (pos - lo) * (v[hi] - v[lo])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="localhost")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    obs = {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": np.zeros(7, np.float32),
        "prompt": "put the black bowl on the plate",
    }
    latencies, infer, batches, errors = [], [], [], []
    lock = threading.Lock()

    def client(i):
        try:
            c = websocket_client_policy.WebsocketClientPolicy(host=a.host, port=a.port)
            for _ in range(a.requests):
                t = time.perf_counter()
                r = c.infer(obs)
                dt = (time.perf_counter() - t) * 1e3
                assert r["actions"].shape[0] > 0 and np.isfinite(r["actions"]).all()
                with lock:
                    latencies.append(dt)
                    infer.append(r["server_timing"]["infer_ms"])
                    batches.append(r["server_timing"].get("batch", 1))
        except Exception as e:  # noqa: BLE001 - counted and reported
            with lock:
                errors.append(f"client {i}: {e!r}")

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(a.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    out = {
        "clients": a.clients,
        "requests_per_client": a.requests,
        "completed": len(latencies),
        "errors": errors,
        "latency_ms": {"p50": quantile(latencies, 0.5), "p99": quantile(latencies, 0.99), "max": max(latencies, default=float("nan"))},
        "server_infer_ms": {"p50": quantile(infer, 0.5), "p99": quantile(infer, 0.99)},
        "batch_mean": sum(batches) / len(batches) if batches else float("nan"),
        "throughput_steps_per_s": len(latencies) / wall,
        "wall_s": wall,
    }
    if a.json:
        print(json.dumps(out))
    else:
        l, s = out["latency_ms"], out["server_infer_ms"]
        print(f"{a.clients} clients × {a.requests} requests: {out['completed']} done, {len(errors)} errors in {wall:.1f} s")
        print(f"client latency p50 {l['p50']:.1f} ms  p99 {l['p99']:.1f} ms  max {l['max']:.1f} ms (queued behind the other clients)")
        print(f"server infer   p50 {s['p50']:.1f} ms  p99 {s['p99']:.1f} ms;  {out['throughput_steps_per_s']:.2f} steps/s")
        print(f"mean batch {out['batch_mean']:.2f} requests per step")
        for e in errors:
            print("error:", e)
    raise SystemExit(1 if errors else 0)


if __name__ == "__main__":
    main()
