#!/usr/bin/env bash
# One go on a GPU machine (benches/gpu/README.md): worldtokens through Vulkan against the PyTorch
# peer on CUDA, at the paper's geometry, everything written to OUT as it is measured.
#
#   benches/gpu/run.sh OUT [--bin PATH] [--vulkan-lib DIR] [--preset full|small|tiny] [--iters N]
#                          [--skip-peer] [--software]
#
# Needs: a prebuilt release `worldtokens` (default target/release/worldtokens or ./worldtokens),
# the Vulkan loader (libvulkan.so.1, system or --vulkan-lib DIR), the NVIDIA Vulkan driver
# manifest (found in the usual places or given as VK_DRIVER_FILES), python3 with torch and
# transformers for the peer. No network, no Rust toolchain. A step that fails is logged and the
# rest still run; the summary table comes last.
set -u

usage() { sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
[ $# -ge 1 ] || usage 2
case "$1" in -h|--help) usage 0 ;; esac
OUT=$1; shift
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
BIN=""; VKLIB=""; PRESET=full; ITERS=20; SKIP_PEER=0; SOFTWARE=0
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) BIN=$2; shift 2 ;;
    --vulkan-lib) VKLIB=$2; shift 2 ;;
    --preset) PRESET=$2; shift 2 ;;
    --iters) ITERS=$2; shift 2 ;;
    --skip-peer) SKIP_PEER=1; shift ;;
    --software) SOFTWARE=1; shift ;;   # rehearsal on a machine without a GPU: lavapipe + the peer on CPU
    -h|--help) usage 0 ;;
    *) echo "unknown argument $1" >&2; usage 2 ;;
  esac
done
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
LOG="$OUT/run.log"
: > "$LOG"
say() { echo "== $*" | tee -a "$LOG"; }
T0=$(date +%s)
elapsed() { echo "$(( $(date +%s) - T0 )) s"; }

# --- the binary and the Vulkan loader -------------------------------------------------------
for b in "$BIN" "$ROOT/target/release/worldtokens" "$ROOT/worldtokens" "$(command -v worldtokens 2>/dev/null)"; do
  if [ -n "$b" ] && [ -x "$b" ]; then BIN=$b; break; fi
done
if [ -z "$BIN" ] || [ ! -x "$BIN" ]; then
  say "no worldtokens binary: build one with 'cargo build --release -p worldtokens-cli' elsewhere and pass --bin"
  exit 1
fi
[ -n "$VKLIB" ] && export LD_LIBRARY_PATH="$VKLIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
WT=("$BIN")
if [ "$SOFTWARE" = 1 ]; then
  export WGPU_BACKEND=vulkan
  export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-$(ls /usr/share/vulkan/icd.d/lvp_icd.*.json 2>/dev/null | head -n 1)}
  WT+=(--software)
  PEER_DEVICE=cpu
else
  if [ -z "${VK_DRIVER_FILES:-}" ] && [ -z "${VK_ICD_FILENAMES:-}" ]; then
    for m in /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json \
             /usr/share/vulkan/icd.d/nvidia_icd.x86_64.json /etc/vulkan/icd.d/nvidia_icd.x86_64.json \
             /usr/local/share/vulkan/icd.d/nvidia_icd.json /usr/share/vulkan/icd.d/nvidia_layers.json; do
      if [ -f "$m" ]; then export VK_DRIVER_FILES=$m; break; fi
    done
  fi
  export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
  PEER_DEVICE=cuda
fi
say "binary $BIN; VK_DRIVER_FILES=${VK_DRIVER_FILES:-${VK_ICD_FILENAMES:-unset}}; LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}"
{ uname -a; nvidia-smi 2>&1 | head -n 15; } >> "$LOG" 2>&1

# run NAME CMD...: stdout to OUT/NAME, stderr to OUT/NAME.log; failures are recorded, not fatal.
FAILED=()
run() {
  local name=$1; shift
  say "$name ($(elapsed) so far)"
  "$@" > "$OUT/$name" 2> "$OUT/$name.log"
  local rc=$?
  if [ $rc -eq 0 ]; then
    tail -n 3 "$OUT/$name.log" >> "$LOG"
  else
    FAILED+=("$name"); echo "   FAILED (exit $rc): see $OUT/$name.log" | tee -a "$LOG"; tail -n 5 "$OUT/$name.log" | tee -a "$LOG"
  fi
}

# --- 1. devices ------------------------------------------------------------------------------
run devices.txt "${WT[@]}" devices
cat "$OUT/devices.txt"

# --- 2. the preset (full: the paper's geometry) on local disk ---------------------------------
PKG=${WT_PACKAGE:-$OUT/$PRESET}
if [ ! -f "$PKG/policy.safetensors" ]; then
  rm -rf "$PKG"
  run synth.txt "${WT[@]}" synth --preset "$PRESET" --out "$PKG"
fi

# --- 3. worldtokens kernels, tune and bench ----------------------------------------------------
# The kernel choices are cached under OUT (so they come back with the results): tune measures
# every candidate at every shape and says what it picked; bench then reads the cache.
export WORLDTOKENS_CACHE=${WORLDTOKENS_CACHE:-$OUT/cache}
run kernels.json "${WT[@]}" kernels --dtype bf16,f16,int8,int4 --iters 5 --json
run tune.txt "${WT[@]}" tune --model "$PKG" --iters 5 --warmup 1
run bench.json "${WT[@]}" bench --model "$PKG" --iters "$ITERS" --warmup 3 --json
run bench-fixed.json "${WT[@]}" --tune off bench --model "$PKG" --iters "$ITERS" --warmup 3 --json

# --- 3b. the GEMM paths against each other (the cooperative-matrix path has never run on a GPU
# before this script): the same observation and seed through WORLDTOKENS_GEMM=register, simt and
# coop; the actions must agree (coop rounds operands to f16: a few 1e-3 of the action scale), and
# each path's bench says what it is worth.
for path in register simt simt16 coop; do
  run "act-$path.json" env WORLDTOKENS_GEMM=$path "${WT[@]}" act --model "$PKG" --seed 7 --json \
    --image "$ROOT/models/assets/primary_224x224.png" --image "$ROOT/models/assets/wrist_300x200.png"
  run "bench-$path.json" env WORLDTOKENS_GEMM=$path "${WT[@]}" bench --model "$PKG" --iters 5 --warmup 1 --json
done
python3 - "$OUT" <<'PY' 2>&1 | tee -a "$OUT/summary.txt"
import json, os, sys
out = sys.argv[1]
load = lambda n: json.load(open(os.path.join(out, n)))
try:
    ref = load("act-register.json")["actions"]
    scale = max(abs(a) for r in ref for a in r)
    for path in ("simt", "simt16", "coop"):
        got = load(f"act-{path}.json")["actions"]
        diff = max(abs(a - b) for ra, rb in zip(ref, got) for a, b in zip(ra, rb))
        print(f"actions {path} vs register: max |diff| {diff:.3g} (max |action| {scale:.3g})")
    for path in ("register", "simt", "simt16", "coop"):
        b = load(f"bench-{path}.json")
        print(f"bench {path}: median {b['step_ms']['median']:.2f} ms, {b['per_step']['dispatches']} dispatches")
    tuned, fixed = load("bench.json"), load("bench-fixed.json")
    k = tuned.get("kernel_choices", {})
    print(f"bench tuned: median {tuned['step_ms']['median']:.2f} ms ({len(k.get('shapes', []))} shapes from "
          f"{k.get('file')}); fixed table: {fixed['step_ms']['median']:.2f} ms")
except Exception as e:  # a failed step is reported above; keep going
    print(f"GEMM path comparison incomplete: {e}")
PY

# --- 3c. the batch sweep: one graph and one submit for B observations (docs/DESIGN.md "Batches").
# Goal on an H100-class GPU: B = 8 at no more than 1.5 × the B = 1 step. The peer's batched
# forward runs beside it in step 4. On the fixed kernel table (--tune off): every batch size has
# GEMMs of new row counts, and measuring each would cost more than the sweep.
BATCHES=${WT_BATCHES:-"1 2 4 8 16 32"}
for b in $BATCHES; do
  run "bench-batch-$b.json" "${WT[@]}" --tune off bench --model "$PKG" --batch "$b" --iters 10 --warmup 2 --json
done

# --- 3d. quantized weights (docs/BENCHMARKS.md, "Quantized weights"): the policy with its
# matrices quantized while loading (what `convert --quantize` writes), each against bf16. Goal on a
# GPU: the DiT and adapter GEMMs at least 1.7x faster in int4 than in bf16 (kernels.json's rows).
for q in int8 int4; do
  run "act-$q.json" "${WT[@]}" act --model "$PKG" --dtype "$q" --seed 7 --json \
    --image "$ROOT/models/assets/primary_224x224.png" --image "$ROOT/models/assets/wrist_300x200.png"
  run "bench-$q.json" "${WT[@]}" bench --model "$PKG" --dtype "$q" --iters 10 --warmup 2 --json
done
python3 - "$OUT" <<'PY' 2>&1 | tee -a "$OUT/summary.txt"
import json, math, os, sys
out = sys.argv[1]
load = lambda n: json.load(open(os.path.join(out, n)))
try:
    ref = [a for r in load("act-register.json")["actions"] for a in r]
    rms = math.sqrt(sum(a * a for a in ref) / len(ref))
    base = load("bench.json")["step_ms"]["median"]
    for q in ("int8", "int4"):
        got = [a for r in load(f"act-{q}.json")["actions"] for a in r]
        err = max(abs(a - b) for a, b in zip(ref, got)) / rms
        ms = load(f"bench-{q}.json")["step_ms"]["median"]
        print(f"{q}: actions max|diff|/RMS {err:.3g} vs bf16; bench median {ms:.2f} ms ({base / ms:.2f}x bf16)")
    k = load("kernels.json")["gemm"]
    for label in sorted({g["label"] for g in k}):
        row = {g["dtype"]: g["median_ms"] for g in k if g["label"] == label}
        if "bf16" in row and "int4-g128" in row:
            print(f"kernels {label}: bf16 {row['bf16']:.3f} ms, int8 {row.get('int8', float('nan')):.3f} ms, "
                  f"int4 {row['int4-g128']:.3f} ms ({row['bf16'] / row['int4-g128']:.2f}x)")
except Exception as e:  # a failed step is reported above; keep going
    print(f"quantized comparison incomplete: {e}")
PY

# --- 4. the PyTorch peer ---------------------------------------------------------------------
PEER="$ROOT/benches/peer/peer.py"
if [ "$SKIP_PEER" = 0 ]; then
  if python3 -c "import torch, transformers" >> "$LOG" 2>&1; then
    python3 -c "import torch, transformers; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'transformers', transformers.__version__)" | tee -a "$LOG"
    run peer-kernels.json python3 "$PEER" kernels --device "$PEER_DEVICE" --dtype bf16 --json
    run peer-bench-eager.json python3 "$PEER" bench --model "$PKG" --device "$PEER_DEVICE" --dtype bf16 --iters "$ITERS" --json
    run peer-bench-compiled.json python3 "$PEER" bench --model "$PKG" --device "$PEER_DEVICE" --dtype bf16 --compile --iters "$ITERS" --json
    # The peer's batched forward at the sweep's sizes after one load (eager: a compiled graph per
    # batch size would cost minutes each); a JSON list, one result per size.
    run peer-bench-batch.json python3 "$PEER" bench --model "$PKG" --device "$PEER_DEVICE" --dtype bf16 \
      --batch "$(echo $BATCHES | tr ' ' ',')" --iters 10 --warmup 2 --json
  else
    FAILED+=(peer); say "python3 cannot import torch and transformers: the peer is skipped"
  fi
fi

# --- 5. the side-by-side table ---------------------------------------------------------------
say "summary ($(elapsed) in all)"
COMPARE="$ROOT/benches/peer/compare.py"
for peer in peer-bench-eager.json peer-bench-compiled.json; do
  if [ -s "$OUT/bench.json" ] && [ -s "$OUT/$peer" ]; then
    echo "--- worldtokens vs $peer" | tee -a "$OUT/summary.txt"
    python3 "$COMPARE" "$OUT/bench.json" "$OUT/$peer" 2>&1 | tee -a "$OUT/summary.txt"
  fi
done
python3 - "$OUT" $BATCHES <<'PY' 2>&1 | tee -a "$OUT/summary.txt"
import json, os, sys
out, batches = sys.argv[1], [int(b) for b in sys.argv[2:]]
def load(name):
    try:
        return json.load(open(os.path.join(out, name)))
    except Exception:  # a failed or skipped step
        return None
peers = load("peer-bench-batch.json")
peers = {p["batch"]: p for p in (peers if isinstance(peers, list) else [peers] if peers else [])}
rows = [(b, load(f"bench-batch-{b}.json"), peers.get(b)) for b in batches]
base = rows[0][1]["step_ms"]["median"] if rows and rows[0][1] else None
print("--- batch sweep (step = all B chunks; goal: B = 8 at <= 1.5x the B = 1 step)")
print(f"{'B':>3} {'wt step ms':>11} {'x B=1':>6} {'wt chunks/s':>12} {'peer eager ms':>14} {'peer chunks/s':>14} {'peer row check':>15}")
for b, wt, peer in rows:
    ws = f"{wt['step_ms']['median']:.2f}" if wt else "-"
    ratio = f"{wt['step_ms']['median'] / base:.2f}" if wt and base else "-"
    wc = f"{wt['chunks_per_second']:.1f}" if wt else "-"
    ps = f"{peer['step_ms']['median']:.2f}" if peer else "-"
    pc = f"{peer['chunks_per_second']:.1f}" if peer else "-"
    chk = peer.get("peer", {}).get("batch_row_vs_alone") if peer else None
    chk = f"{chk:.1e}" if chk is not None else "-"
    print(f"{b:>3} {ws:>11} {ratio:>6} {wc:>12} {ps:>14} {pc:>14} {chk:>15}")
PY
if [ -s "$OUT/kernels.json" ] && [ -s "$OUT/peer-kernels.json" ]; then
  echo "--- kernels" | tee -a "$OUT/summary.txt"
  python3 "$COMPARE" --kernels "$OUT/kernels.json" "$OUT/peer-kernels.json" 2>&1 | tee -a "$OUT/summary.txt"
fi
if [ ${#FAILED[@]} -gt 0 ]; then
  say "failed steps: ${FAILED[*]} (logs in $OUT)"; exit 1
fi
say "all steps done; files in $OUT"
