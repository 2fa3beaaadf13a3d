#!/usr/bin/env bash
# worldtokens on lavapipe against the PyTorch peer on the same CPU, in one run: the `small` and
# `full` presets, bf16 and f32, the kernel shapes, and the full-size fidelity check; Markdown tables
# in OUT/summary.md (benches/peer/README.md; the results are in docs/BENCHMARKS.md).
#
#   PYTHON=/tmp/peer-venv/bin/python benches/peer/cpu_side_by_side.sh OUT
#       [--presets "small full"] [--iters-small 10] [--iters-full 3] [--warmup-small 2] [--warmup-full 1]
#       [--dtypes "bf16 f32"] [--no-fidelity] [--no-kernels] [--compile-small]
#       [--sides "engine peer"] [--append]
#
# PYTHON: an interpreter with benches/peer/requirements.txt installed (default python3). Packages
# are synthesized into OUT/pkgs (or taken from WT_PKGS=DIR with DIR/small, DIR/full). At full size
# the engine in f32 holds about 20 GB while it loads (lavapipe keeps the weights twice until the
# first submit): nothing else big should run beside it. About 45 minutes on the project's 2 cores
# when they are otherwise idle; several times that when other work shares them (contention.tsv).
set -u
usage() { sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
[ $# -ge 1 ] || usage 2
case "$1" in -h|--help) usage 0 ;; esac
OUT=$1; shift
PRESETS="small full"; ITERS_SMALL=10; ITERS_FULL=3; WARM_SMALL=2; WARM_FULL=1; DTYPES="bf16 f32"
FIDELITY=1; KERNELS=1; COMPILE_SMALL=0; SIDES="engine peer"; APPEND=0
while [ $# -gt 0 ]; do
  case "$1" in
    --presets) PRESETS=$2; shift 2 ;;
    --iters-small) ITERS_SMALL=$2; shift 2 ;;
    --iters-full) ITERS_FULL=$2; shift 2 ;;
    --warmup-small) WARM_SMALL=$2; shift 2 ;;
    --warmup-full) WARM_FULL=$2; shift 2 ;;
    --dtypes) DTYPES=$2; shift 2 ;;
    --no-fidelity) FIDELITY=0; shift ;;
    --no-kernels) KERNELS=0; shift ;;
    --compile-small) COMPILE_SMALL=1; shift ;;
    --sides) SIDES=$2; shift 2 ;;          # rerun one side only
    --append) APPEND=1; shift ;;           # keep OUT's earlier results, logs and contention rows
    *) echo "unknown argument $1" >&2; usage 2 ;;
  esac
done
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PYTHON:-python3}
BIN=${WT_BIN:-$ROOT/target/release/worldtokens}
PEER="$ROOT/benches/peer/peer.py"
COMPARE="$ROOT/benches/peer/compare.py"
mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
LOG="$OUT/run.log"; [ "$APPEND" = 1 ] || { : > "$LOG"; rm -f "$OUT/setting.txt"; }
say() { echo "== $(date +%H:%M:%S) $*" | tee -a "$LOG"; }

export WGPU_BACKEND=vulkan
export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-$(ls /usr/share/vulkan/icd.d/lvp_icd.*.json 2>/dev/null | head -n 1)}
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
if [ ! -x "$BIN" ]; then
  say "building the release CLI"; (cd "$ROOT" && cargo build --release -p worldtokens-cli) >> "$LOG" 2>&1 || exit 1
fi
"$PY" -c "import torch, transformers" || { echo "$PY cannot import torch and transformers (benches/peer/README.md)"; exit 1; }

# The machine is shared (other builds and tests may run on the same 2 cores): before each
# measurement wait until the CPUs are quiet (others busy < QUIET of all cores over 3 s, up to
# MAX_WAIT s), and afterwards record how much CPU time others took during it (contention.tsv).
# NICE (default 0) sets the measured processes' nice value; with the kernel's autogroup
# scheduling (sched_autogroup_enabled) it only ranks them against this script's own session, not
# against other sessions' work, so it does not shield a measurement from a busy machine.
QUIET=${QUIET:-0.25}; MAX_WAIT=${MAX_WAIT:-120}; NCPU=$(nproc); HZ=$(getconf CLK_TCK)
NICE=${NICE:-0}
# The setting, once.
{
  echo "commit: $(cd "$ROOT" && git rev-parse --short HEAD)$(cd "$ROOT" && git diff --quiet HEAD -- . 2>/dev/null || echo ' (working tree differs)')"
  echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) cores, $(free -g | awk '/Mem:/{print $2}') GiB"
  echo "engine binary: $BIN ($(stat -c %y "$BIN" | cut -d. -f1); WT_BIN= to pass a copy that concurrent builds cannot replace)"
  echo "kernel: $(uname -sr)"
  echo "python: $("$PY" -c 'import sys, torch, transformers; print(sys.version.split()[0], "torch", torch.__version__, "transformers", transformers.__version__, "threads", torch.get_num_threads())')"
  echo "engine: $("$BIN" --software devices 2>/dev/null | grep -i -m1 llvmpipe | sed 's/ *<- picked//' || echo '?')"
  echo "priority: nice $NICE for every measured step; quiet threshold $QUIET, wait at most $MAX_WAIT s"
} | tee -a "$OUT/setting.txt" | tee -a "$LOG"

busy_jiffies() { awk '/^cpu /{print $2+$3+$4+$7+$8+$9}' /proc/stat; }
wait_quiet() {
  local waited=0 b0 b1 frac
  while :; do
    b0=$(busy_jiffies); sleep 3; b1=$(busy_jiffies)
    frac=$(awk -v d=$((b1 - b0)) -v n="$NCPU" -v hz="$HZ" 'BEGIN{printf "%.2f", d / (3 * n * hz)}')
    if awk -v f="$frac" -v q="$QUIET" 'BEGIN{exit !(f < q)}'; then echo "$frac"; return; fi
    waited=$((waited + 3))
    if [ "$waited" -ge "$MAX_WAIT" ]; then echo "$frac (gave up waiting)"; return; fi
  done
}
[ "$APPEND" = 1 ] && [ -f "$OUT/contention.tsv" ] || echo -e "step\twall_s\town_cpu_s\tothers_cpu_share" > "$OUT/contention.tsv"
FAILED=()
# run NAME CMD...: stdout to OUT/NAME, stderr to OUT/NAME.log.
run() {
  local name=$1; shift
  local q; q=$(wait_quiet)
  say "$name (CPU busy before it: $q of all $NCPU cores)"
  local b0; b0=$(busy_jiffies)
  nice -n "$NICE" /usr/bin/time -f "%e %U %S" -o "$OUT/$name.time" "$@" > "$OUT/$name" 2> "$OUT/$name.log"
  local rc=$?
  local b1; b1=$(busy_jiffies)
  read -r wall u s < "$OUT/$name.time" 2>/dev/null || { wall=0; u=0; s=0; }
  awk -v n="$name" -v w="${wall:-0}" -v u="${u:-0}" -v s="${s:-0}" -v d=$((b1 - b0)) -v hz="$HZ" -v c="$NCPU" \
    'BEGIN{o = d / hz - u - s; if (o < 0) o = 0; printf "%s\t%.1f\t%.1f\t%.3f\n", n, w, u + s, (w > 0 ? o / (w * c) : 0)}' \
    >> "$OUT/contention.tsv"
  echo "   $(tail -n 1 "$OUT/contention.tsv" | awk -F'\t' '{printf "%.0f s; others took %.0f%% of the CPUs meanwhile", $2, 100 * $4}')" | tee -a "$LOG"
  if [ $rc -ne 0 ]; then FAILED+=("$name"); echo "   FAILED (exit $rc): $OUT/$name.log" | tee -a "$LOG"; tail -n 5 "$OUT/$name.log" | tee -a "$LOG"; fi
}

side() { echo " $SIDES " | grep -q " $1 "; }
PKGS=${WT_PKGS:-$OUT/pkgs}
mkdir -p "$PKGS"
for p in $PRESETS; do
  if [ ! -f "$PKGS/$p/policy.safetensors" ]; then
    rm -rf "${PKGS:?}/$p"; run "synth-$p.txt" "$BIN" synth --preset "$p" --out "$PKGS/$p"
  fi
done

if [ "$KERNELS" = 1 ] && side engine && side peer; then
  dt=$(echo "$DTYPES" | tr ' ' ',')
  run engine-kernels.json "$BIN" --software kernels --dtype "$dt" --iters 3 --json
  run peer-kernels.json "$PY" "$PEER" kernels --device cpu --dtype "$dt" --iters 5 --json
fi

for p in $PRESETS; do
  if [ "$p" = full ]; then it=$ITERS_FULL; wu=$WARM_FULL; else it=$ITERS_SMALL; wu=$WARM_SMALL; fi
  for d in $DTYPES; do
    # Engine and peer back to back, with the same package, protocol and iteration counts.
    side engine && run "engine-$p-$d.json" "$BIN" --software bench --model "$PKGS/$p" --dtype "$d" --iters "$it" --warmup "$wu" --json
    side peer && run "peer-$p-$d.json" "$PY" "$PEER" bench --model "$PKGS/$p" --device cpu --dtype "$d" --iters "$it" --warmup "$wu" --json
  done
  if [ "$p" = small ] && [ "$COMPILE_SMALL" = 1 ] && side peer; then
    run "peer-$p-bf16-compiled.json" "$PY" "$PEER" bench --model "$PKGS/$p" --device cpu --dtype bf16 --compile \
      --iters "$it" --warmup "$((wu + 3))" --json
  fi
done

if [ "$FIDELITY" = 1 ] && echo " $PRESETS " | grep -q " full "; then
  run fidelity-full.txt "$PY" "$ROOT/benches/peer/fidelity.py" --model "$PKGS/full" --engine "$BIN" \
    --out "$OUT/fidelity-full" --json "$OUT/fidelity-full.json"
fi

# The tables.
S="$OUT/summary.md"
{
  echo "# worldtokens (lavapipe) vs the PyTorch peer (CPU)"; echo
  sed 's/^/    /' "$OUT/setting.txt"; echo
  for p in $PRESETS; do
    for d in $DTYPES; do
      if [ -s "$OUT/engine-$p-$d.json" ] && [ -s "$OUT/peer-$p-$d.json" ]; then
        echo "## $p, $d"; echo
        "$PY" "$COMPARE" --markdown "$OUT/engine-$p-$d.json" "$OUT/peer-$p-$d.json"; echo
      fi
    done
    if [ -s "$OUT/peer-$p-bf16-compiled.json" ] && [ -s "$OUT/engine-$p-bf16.json" ]; then
      echo "## $p, bf16, peer torch.compile"; echo
      "$PY" "$COMPARE" --markdown "$OUT/engine-$p-bf16.json" "$OUT/peer-$p-bf16-compiled.json"; echo
    fi
  done
  if [ -s "$OUT/engine-kernels.json" ] && [ -s "$OUT/peer-kernels.json" ]; then
    echo "## kernels"; echo
    "$PY" "$COMPARE" --markdown --kernels "$OUT/engine-kernels.json" "$OUT/peer-kernels.json"; echo
  fi
  if [ -s "$OUT/fidelity-full.txt" ]; then
    echo "## fidelity, full preset"; echo; sed 's/^/    /' "$OUT/fidelity-full.txt"; echo
  fi
  echo "## contention (CPU time others used during each step, as a share of all cores)"; echo
  sed 's/^/    /' "$OUT/contention.tsv"; echo
} > "$S" 2>> "$LOG"
cat "$S"
if [ ${#FAILED[@]} -gt 0 ]; then say "failed: ${FAILED[*]}"; exit 1; fi
say "done; files in $OUT"
