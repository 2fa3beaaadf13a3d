#!/usr/bin/env bash
# Two `worldtokens` binaries' servers under the same load, back to back in one run (a before and
# an after): each serves the tiny preset on lavapipe, `benches/serve_load.py` drives it through
# the real openpi client, and one JSON line per binary is printed. A warm-up pass per server
# compiles its step first, so neither pays the compile in its numbers.
#
#   benches/serve_compare.sh OLD_BIN NEW_BIN [CLIENTS] [REQUESTS]
#
# Needs python3 with the packages of cli/tests/requirements-serve.txt (PYTHON=... to choose one).
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 clients=${3:-4} requests=${4:-10}
py=${PYTHON:-python3}
pkg=$(mktemp -d)/tiny
"$new" synth --preset tiny --out "$pkg" >/dev/null
for bin in "$old" "$new"; do
  log=$(mktemp)
  "$bin" --software serve --port 0 --model "$pkg" 2>"$log" &
  pid=$!
  port=""
  for _ in $(seq 600); do
    port=$(sed -n 's/^listening on ws:\/\/[^ ]*:\([0-9]*\).*/\1/p' "$log")
    [ -n "$port" ] && break
    sleep 0.1
  done
  [ -n "$port" ] || { cat "$log"; kill $pid; exit 1; }
  "$py" benches/serve_load.py --port "$port" --clients 1 --requests 2 --json >/dev/null
  printf '{"binary": "%s", "result": %s}\n' "$bin" "$("$py" benches/serve_load.py --port "$port" --clients "$clients" --requests "$requests" --json)"
  kill -INT $pid
  wait $pid || true
done
