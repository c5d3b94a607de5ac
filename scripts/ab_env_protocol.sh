#!/usr/bin/env bash
# Before/after of the env worker protocol, in one run on one machine: `dtpipe eval` of one small
# DT policy on the same episodes, alternately with an older build and its worker (OLD_BIN, and
# OLD_PYTHON: that checkout's python/ folder, put first on PYTHONPATH so its workers import its
# dtpipe_sim) and with this checkout's (NEW_BIN and the venv's dtpipe_sim). The policy never
# succeeds (2 training steps), so every episode runs to the horizon and each row steps as often.
# Prints a Markdown table: env steps/s, the policy's ms per step, and the rest of a step's wall
# time per env step (bridge and simulator).
#
# Usage: OLD_BIN=PATH OLD_PYTHON=DIR scripts/ab_env_protocol.sh [WORK_DIR]
#   (NEW_BIN=PATH, default target/debug/dtpipe; EPISODES=N per row, default 16; HORIZON=N,
#    default 100; WORKERS="1 2"; ROUNDS=N, default 3; CONTEXT=K, default 3; TASK=lift)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/ab-env-protocol}
: "${OLD_BIN:?OLD_BIN=path to the older dtpipe binary}"
: "${OLD_PYTHON:?OLD_PYTHON=the python/ folder of the older checkout}"
new_bin=${NEW_BIN:-target/debug/dtpipe}
episodes=${EPISODES:-16}
horizon=${HORIZON:-100}
workers=${WORKERS:-"1 2"}
rounds=${ROUNDS:-3}
k=${CONTEXT:-3}
task=${TASK:-lift}
policy=$work/policy-k$k.onnx
py=.venv/bin/python
mkdir -p "$work"
export DTPIPE_LOG=warn
load=$(cut -d' ' -f1-3 /proc/loadavg)

source scripts/lib/bench_policy.sh
make_bench_policy "$new_bin" "$work" "$task" "$k" "$policy"

run() { # side workers round
  local side=$1 w=$2 round=$3 report="$work/eval-$1-w$2-r$3.json"
  if [ "$side" = old ]; then
    PYTHONPATH="$OLD_PYTHON${PYTHONPATH:+:$PYTHONPATH}" "$OLD_BIN" eval --policy "$policy" \
      --task "$task" --episodes "$episodes" --horizon "$horizon" --workers "$w" \
      --target-rtg 10000 --report "$report" --overwrite >/dev/null
  else
    "$new_bin" eval --policy "$policy" --task "$task" --episodes "$episodes" \
      --horizon "$horizon" --workers "$w" --target-rtg 10000 --report "$report" \
      --overwrite >/dev/null
  fi
  "$py" - "$report" "$side" "$round" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t = r["throughput"]
rest = 1e3 * t["wall_s"] / t["env_steps"] * r["workers"] - t["policy_ms_per_step"]
print(f"| {r['workers']} | {sys.argv[2]} | {sys.argv[3]} | {t['env_steps']} | {t['wall_s']:.1f} | "
      f"{t['env_steps_per_s']:.1f} | {t['policy_ms_per_step']:.2f} | {rest:.2f} |")
PY
}

echo "| workers | build | round | env steps | wall s | env steps/s | policy ms/step | rest ms per worker step |"
echo "|---|---|---|---|---|---|---|---|"
for w in $workers; do
  for round in $(seq 1 "$rounds"); do
    # Alternate which side goes first, so a drift in the machine's speed hits both alike.
    if [ $((round % 2)) = 1 ]; then order="old new"; else order="new old"; fi
    for side in $order; do run "$side" "$w" "$round"; done
  done
done
echo
echo "policy: small, K = $k; old: $OLD_BIN with $OLD_PYTHON; new: $new_bin; machine:" \
  "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores, load average" \
  "before the run: $load"
