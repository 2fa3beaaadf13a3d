#!/usr/bin/env python3
"""Chunk boundaries with and without real-time chunking, the async loop simulated at fixed rates.

    rtc_smoothness.py --model PKG [--rates 10,20,50] [--latency-ms 61.85] [--execute 4] [--periods 40]
                      [--software] [--plot docs/rtc_trajectories.png] [--json]

`worldtokens.RealTimeController` runs the policy on a simulated robot clock: one `step()` per
control period, and a chunk in flight is let arrive after exactly d periods, d = ceil(latency ×
rate) (the paper's 61.85 ms per chunk by default: d = 1, 2, 4 at 10, 20, 50 Hz), so each run is
deterministic whatever the adapter's real speed. Each period's observation is the same two sample
views with a slowly moving state and its own noise seed. For each rate, guided (RTC) and plain:

* `switch_jump`: the largest change between consecutive executed actions at a chunk switch;
  `inner_jump`: the same within chunks (the policy's own step-to-step motion, for scale);
* `prefix_error`: the largest difference between a new chunk's rows for the d periods that passed
  while it was computed and the actions the robot executed in them, over the action range.

The first chunk computed in the background is left out of both: its request had no measured delay
yet (the controller assumes 1 period), so it describes the start, not the steady loop.

Needs the Python module (`pip install ./python`) and, for --plot, matplotlib.
"""

import argparse
import json
import math
import pathlib

import numpy as np

import worldtokens

ROOT = pathlib.Path(__file__).resolve().parents[1]
VIEWS = [ROOT / "models" / "assets" / "primary_224x224.png", ROOT / "models" / "assets" / "wrist_300x200.png"]


def simulate(policy, hz, delay, execute, periods, guided, state_dim):
    images = [worldtokens.load_image(str(v)) for v in VIEWS]
    c = worldtokens.RealTimeController(policy, control_hz=hz, execution_horizon=execute, guided=guided)
    for t in range(periods):
        obs = {"images": images, "instruction": "put the black bowl on the plate", "seed": t}
        if state_dim:
            obs["state"] = np.full(state_dim, 0.01 * t, np.float32)
        c.step(obs)
        if c.periods_in_flight == delay - 1:
            c.wait()
    executed = np.array(c.executed)
    # Steady state: from the second chunk computed in the background on (see the docstring).
    arrived = list(zip(c.history[1:], c.delays))[1:]
    switches = [start + d for (start, _), d in arrived]
    jumps = np.abs(np.diff(executed, axis=0)).max(axis=1)  # jumps[t - 1]: period t-1 → t (0-based)
    at_switch = [jumps[s - 2] for s in switches if 2 <= s <= len(executed)]
    inner = [j for i, j in enumerate(jumps) if i + 2 not in switches]
    span = float(executed.max() - executed.min()) or 1.0
    prefix = 0.0
    for (start, chunk), d in arrived:
        rows = min(d, len(chunk))
        got = executed[start - 1:start - 1 + rows]
        prefix = max(prefix, float(np.abs(chunk[: len(got)] - got).max()))
    return {
        "delays": c.delays,
        "misses": c.misses,
        "switch_jump": float(max(at_switch, default=0.0)),
        "inner_jump": float(np.median(inner)) if inner else 0.0,
        "prefix_error": prefix / span,
        "executed": executed,
        "switches": switches,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--rates", default="10,20,50")
    ap.add_argument("--latency-ms", type=float, default=61.85)
    ap.add_argument("--execute", type=int, default=4)
    ap.add_argument("--periods", type=int, default=40)
    ap.add_argument("--software", action="store_true")
    ap.add_argument("--plot", default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    policy = worldtokens.Policy(a.model, software=a.software)
    state_dim = policy.metadata["state_dim"]
    rows = []
    for hz in [float(r) for r in a.rates.split(",")]:
        delay = max(1, math.ceil(a.latency_ms / 1e3 * hz))
        runs = {g: simulate(policy, hz, delay, a.execute, a.periods, g, state_dim) for g in (True, False)}
        rows.append((hz, delay, runs))
    if a.json:
        out = [{"hz": hz, "delay": d, **{("rtc" if g else "plain"): {k: v for k, v in r.items() if k not in ("executed", "switches")}
                                          for g, r in runs.items()}} for hz, d, runs in rows]
        print(json.dumps(out))
    else:
        print(f"{'Hz':>4} {'d':>2} | {'jump at switch':>15} {'(plain)':>9} | {'within chunks':>13} | {'prefix error':>12} {'(plain)':>9} | misses")
        for hz, d, runs in rows:
            g, p = runs[True], runs[False]
            print(f"{hz:>4.0f} {d:>2} | {g['switch_jump']:>15.4f} {p['switch_jump']:>9.4f} | {g['inner_jump']:>13.4f} | "
                  f"{g['prefix_error']:>12.2e} {p['prefix_error']:>9.2e} | {g['misses']}/{p['misses']}")
    if a.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        hz, d, runs = rows[min(1, len(rows) - 1)]
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for g, style in ((False, "--"), (True, "-")):
            r = runs[g]
            last = r["switches"][2] + 3 if len(r["switches"]) > 2 else len(r["executed"])
            ax.plot(np.arange(1, last + 1), r["executed"][:last, 0], style, label="RTC" if g else "plain", marker=".")
        for s in runs[True]["switches"][:3]:
            ax.axvline(s, color="grey", lw=0.6)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel(f"control period ({hz:.0f} Hz, delay {d})")
        ax.set_ylabel("action dimension 0")
        ax.set_title("executed actions across three chunk switches (grey lines)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(a.plot, dpi=110)
        print(f"plot: {a.plot}")


if __name__ == "__main__":
    main()
