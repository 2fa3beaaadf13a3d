#!/usr/bin/env bash
# Two `worldtokens` binaries' servers under the same load, back to back in one run (a before and
# an after): each serves the tiny preset on lavapipe, `benches/serve_load.py` drives it through
# the real openpi client, and one JSON line per binary is printed. A warm-up pass per server
# compiles its step first, so neither pays the compile in its numbers.
#
#   benches/serve_compare.sh OLD_BIN NEW_BIN [CLIENTS] [REQUESTS]
#
# OLD_ARGS / NEW_ARGS add flags to each server, so one binary can be compared with itself under
# two settings, and PRESET picks the synthesized policy (tiny). Dynamic batching, say:
#   OLD_ARGS="--max-batch 1" NEW_ARGS="--max-batch 8" benches/serve_compare.sh BIN BIN 8 6
#
# Needs python3 with the packages of cli/tests/requirements-serve.txt (PYTHON=... to choose one).
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 clients=${3:-4} requests=${4:-10}
py=${PYTHON:-python3}
pkg=$(mktemp -d)/tiny
"$new" synth --preset "${PRESET:-tiny}" --out "$pkg" >/dev/null
for which in old new; do
  if [ $which = old ]; then bin=$old args=${OLD_ARGS:-}; else bin=$new args=${NEW_ARGS:-}; fi
  log=$(mktemp)
  # shellcheck disable=SC2086 # the flags are words
  "$bin" --software serve --port 0 --model "$pkg" $args 2>"$log" &
  pid=$!
  port=""
  for _ in $(seq 600); do
    port=$(sed -n 's/^listening on ws:\/\/[^ ]*:\([0-9]*\).*/\1/p' "$log")
    [ -n "$port" ] && break
    sleep 0.1
  done
  [ -n "$port" ] || { cat "$log"; kill $pid; exit 1; }
  # The warm-up runs the measured load's shape once, so every batch size it forms is compiled.
  "$py" benches/serve_load.py --port "$port" --clients "$clients" --requests 2 --json >/dev/null
  printf '{"binary": "%s", "args": "%s", "result": %s}\n' "$bin" "$args" "$("$py" benches/serve_load.py --port "$port" --clients "$clients" --requests "$requests" --json)"
  kill -INT $pid
  wait $pid || true
done
