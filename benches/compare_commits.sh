#!/usr/bin/env bash
# Two commits side by side on this machine's adapter: each built in release in a worktree of its
# own, then run in the same session, alternating, so both see the same machine state.
#
#   benches/compare_commits.sh BASE [HEAD] [--full] [--iters N] [--rounds R]
#
# Per round: `bench --json` of the built-in `small` preset (and with --full the `full` preset,
# synthesized once into the shared cache folder, ~5.6 GB) for BASE then HEAD, and `kernels --json`
# for both. Prints each run's median and HEAD / BASE; the medians of the rounds decide. HEAD
# defaults to the working tree's commit. Results go to target/compare/ (JSON per run, summary.txt).
# On lavapipe: WGPU_BACKEND=vulkan VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json.
set -euo pipefail

usage() { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
[ $# -ge 1 ] || usage 2
case "$1" in -h|--help) usage 0 ;; esac
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BASE=$(git -C "$ROOT" rev-parse --short "$1"); shift
HEAD=$(git -C "$ROOT" rev-parse --short HEAD)
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then HEAD=$(git -C "$ROOT" rev-parse --short "$1"); shift; fi
FULL=0; ITERS=5; ROUNDS=2
while [ $# -gt 0 ]; do
  case "$1" in
    --full) FULL=1; shift ;;
    --iters) ITERS=$2; shift 2 ;;
    --rounds) ROUNDS=$2; shift 2 ;;
    *) echo "unknown argument $1" >&2; usage 2 ;;
  esac
done
OUT="$ROOT/target/compare"
mkdir -p "$OUT"

# One worktree and target folder per side (base, head): a later comparison rebuilds incrementally.
build() {
  local rev=$1 side=$2 dir="$OUT/src-$2"
  if [ ! -d "$dir" ]; then git -C "$ROOT" worktree add --detach "$dir" "$rev" >/dev/null; fi
  git -C "$dir" checkout -q --detach "$rev"
  echo "== building $rev ($side)" >&2
  (cd "$dir" && CARGO_TARGET_DIR="$OUT/target-$side" cargo build --release -q -p worldtokens-cli)
  echo "$OUT/target-$side/release/worldtokens"
}
BIN_BASE=$(build "$BASE" base)
BIN_HEAD=$(build "$HEAD" head)

median() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["step_ms"]["median"])' "$1"; }
run_bench() { # bin rev preset round
  local f="$OUT/bench-$3-$2-r$4.json"
  "$1" bench --preset "$3" --iters "$ITERS" --warmup 1 --json > "$f"
  echo "$3 $2 round $4: median $(median "$f") ms, $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["per_step"]["dispatches"])' "$f") dispatches" >&2
}
PRESETS="small"; [ "$FULL" = 1 ] && PRESETS="small full"
for r in $(seq 1 "$ROUNDS"); do
  for p in $PRESETS; do
    run_bench "$BIN_BASE" "$BASE" "$p" "$r"
    run_bench "$BIN_HEAD" "$HEAD" "$p" "$r"
  done
  "$BIN_BASE" kernels --json > "$OUT/kernels-$BASE-r$r.json"
  "$BIN_HEAD" kernels --json > "$OUT/kernels-$HEAD-r$r.json"
done

python3 - "$OUT" "$BASE" "$HEAD" "$ROUNDS" $PRESETS <<'EOF' | tee "$OUT/summary.txt"
import json, statistics, sys
out, base, head, rounds, presets = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5:]
load = lambda f: json.load(open(f"{out}/{f}"))
print(f"adapter: {load(f'bench-{presets[0]}-{head}-r1.json')['adapter']}")
print(f"| preset | {base} median ms | {head} median ms | {head} / {base} | dispatches {base} → {head} |")
print("|---|---:|---:|---:|---|")
for p in presets:
    m = {c: statistics.median(load(f"bench-{p}-{c}-r{r}.json")["step_ms"]["median"] for r in range(1, rounds + 1)) for c in (base, head)}
    d = {c: load(f"bench-{p}-{c}-r1.json")["per_step"]["dispatches"] for c in (base, head)}
    print(f"| {p} | {m[base]:.1f} | {m[head]:.1f} | {m[head] / m[base]:.3f} | {d[base]} → {d[head]} |")
print()
print(f"| GEMM (bf16) | {base} GFLOPS | {head} GFLOPS | {head} / {base} |")
print("|---|---:|---:|---:|")
# Rows matched by shape and dtype (the two commits' lists and labels may differ); only shared shapes compare.
key = lambda row: (row.get("m"), row.get("k"), row.get("n"), row.get("dtype"))
label = {k: row["label"].replace("|", "\\|") for k, row in ((key(r), r) for side in (base, head) for r in load(f"kernels-{side}-r1.json")["gemm"])}
g = {c: [{key(row): row for row in load(f"kernels-{c}-r{r}.json")["gemm"]} for r in range(1, rounds + 1)] for c in (base, head)}
shared = [k for k in g[head][0] if k in g[base][0]]
for k in shared:
    val = {c: statistics.median(run[k]["gflops"] for run in g[c]) for c in (base, head)}
    print(f"| {label[k]} {k[0]}x{k[1]}x{k[2]} | {val[base]:.1f} | {val[head]:.1f} | {val[head] / val[base]:.2f} |")
for c in (base, head):
    only = [f"{label[k]} {k[0]}x{k[1]}x{k[2]}" for k in g[c][0] if k not in g[base if c == head else head][0]]
    if only:
        print(f"\nonly in {c}'s shape list: {', '.join(only)}")
EOF
