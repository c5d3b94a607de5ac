#!/usr/bin/env bash
# Collection throughput and bridge overhead.
#
#   bash scripts/bench_collect.sh [EPISODES]
#
# 1. `dtpipe collect --task lift --tier mg` (fixed 150-step rollouts) with 1, 2 and 4 workers:
#    env steps/s of the collection itself (worker start-up excluded), from collect's summary.
# 2. Bridge overhead per step: the same Lift steps timed from Rust through the worker protocol
#    and, inside the worker, the op alone (the `timing` request flag), so the difference is what
#    the bridge adds to stepping the env directly in Python; plus a no-op request's round trip.
#
# Release builds: the bridge's share is small enough that an unoptimised JSON parse shows
# (~5.5 % per step in a dev build against ~4.5 % in release). Needs the set-up's venv
# (bash scripts/setup.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

EPISODES=${1:-16}
STEPS=${BENCH_STEPS:-1000}
PY=${DTPIPE_PYTHON:-.venv/bin/python}
[ -x "$PY" ] || { echo "no simulator venv at $PY: run bash scripts/setup.sh" >&2; exit 1; }
export MUJOCO_GL=${MUJOCO_GL:-disable}

cargo build -q --release -p dtpipe-cli
cargo build -q --release -p dtpipe-envs --example bridge_bench
DTPIPE=target/release/dtpipe
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT

echo "## collection throughput (lift mg, $EPISODES episodes x 150 steps, $(nproc) cores)"
echo "| workers | steps | env steps/s |"
echo "|---:|---:|---:|"
for W in 1 2 4; do
    line=$(DTPIPE_LOG=warn "$DTPIPE" collect --task lift --tier mg --episodes "$EPISODES" \
        --workers "$W" --output "$OUT/mg_$W.hdf5")
    steps=$(sed -E 's/.* ([0-9]+) steps in .*/\1/' <<<"$line")
    rate=$(sed -E 's/.*\(([0-9]+) steps\/s.*/\1/' <<<"$line")
    echo "| $W | $steps | $rate |"
done

echo
echo "## bridge overhead per step (lift, $STEPS steps)"
target/release/examples/bridge_bench "$STEPS"
