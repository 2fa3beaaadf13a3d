#!/bin/sh
# Soak run (docs/RELIABILITY.md): 10,000 control steps of the `tiny` preset on one compiled step,
# in release: the same noise every 100th step must give bit-identical actions, the engine's GPU
# object counters and the resident memory must stay flat, and the cache folder must not change.
# CI runs the same test with 200 steps. Usage: benches/soak.sh [STEPS]
set -eu
cd "$(dirname "$0")/.."
SOAK_STEPS="${1:-10000}" exec cargo test --release -p worldtokens-runtime --test soak -- --nocapture
