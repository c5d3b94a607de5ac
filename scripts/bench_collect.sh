#!/usr/bin/env bash
# Collection throughput and bridge overhead.
#
#   bash scripts/bench_collect.sh [EPISODES]
#
# 1. `dtpipe collect --task lift --tier mg` (fixed 150-step rollouts) with 1, 2 and 4 workers:
#    env steps/s of the collection itself (worker start-up excluded), from collect's summary.
# 2. Bridge overhead per step: Lift steps timed from Rust through the worker protocol, against
#    the same step served inside Python with no pipe and no framing (the worker's own handler,
#    JSON included, and the bare op), plus a no-op request's round trip.
#
# The Rust side is a dev build: its cost is the pipe and JSON, not optimisation-sensitive
# compute. Needs the set-up's venv (bash scripts/setup.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

EPISODES=${1:-16}
STEPS=${BENCH_STEPS:-1000}
PY=${DTPIPE_PYTHON:-.venv/bin/python}
[ -x "$PY" ] || { echo "no simulator venv at $PY: run bash scripts/setup.sh" >&2; exit 1; }
export MUJOCO_GL=${MUJOCO_GL:-disable}

cargo build -q -p dtpipe-cli
cargo build -q -p dtpipe-envs --example bridge_bench
DTPIPE=target/debug/dtpipe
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
"$PY" - "$STEPS" <<'PYEOF'
import json, sys, time
from dtpipe_sim.worker import SimWorker

steps = int(sys.argv[1])
w = SimWorker()
w.op_make({"task": "lift"})
w.op_reset({"seed": 0})
action = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
req = json.dumps({"op": "step", "action": action}).encode()
for _ in range(20):
    w.op_step({"action": action})
t = time.perf_counter()
for _ in range(steps):
    w.op_step({"action": action})
bare = (time.perf_counter() - t) / steps * 1e6
t = time.perf_counter()
for _ in range(steps):
    json.dumps(w.handle(req), separators=(",", ":")).encode()
handled = (time.perf_counter() - t) / steps * 1e6
print(f"python_op_step_us {bare:.1f}")
print(f"python_handle_json_us {handled:.1f}")
PYEOF
target/debug/examples/bridge_bench "$STEPS"
