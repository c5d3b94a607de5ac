#!/usr/bin/env bash
# Benchmark of `dtpipe eval` (release build): env steps/s with 1, 2, 4 and 8 env workers, under
# both batchings (as-ready and lockstep, alternating: each pair runs twice, in swapped order), and
# a small DT policy (K = $CONTEXT, default 20; 2 training steps: the weights do not matter for
# speed, and a policy that never succeeds runs every episode to the horizon, so each row steps the
# same number of times), the policy's ms per batched step and its share of wall time; then the
# same number of steps of the same env in one plain Python process (python/bench/env_steps.py).
# Prints a Markdown table. Usage: scripts/bench_eval.sh [WORK_DIR]
#   (EPISODES=N per row, default 16; HORIZON=N, default 100; WORKERS="1 2 4 8"; TASK=lift;
#    BATCHING="as-ready lockstep"; CONTEXT=K, default 20; DTPIPE_BIN=PATH to time another build
#    instead of building release)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench-eval}
episodes=${EPISODES:-16}
horizon=${HORIZON:-100}
workers=${WORKERS:-"1 2 4 8"}
task=${TASK:-lift}
batchings=${BATCHING:-"as-ready lockstep"}
k=${CONTEXT:-20}
policy=$work/policy-k$k.onnx
mkdir -p "$work"
export DTPIPE_LOG=warn
load=$(cut -d' ' -f1-3 /proc/loadavg)

bash scripts/setup.sh >&2
if [ -n "${DTPIPE_BIN:-}" ]; then
  dtpipe=$DTPIPE_BIN
else
  cargo build --release --bin dtpipe >&2
  dtpipe=target/release/dtpipe
fi
py=.venv/bin/python

source scripts/lib/bench_policy.sh
make_bench_policy "$dtpipe" "$work" "$task" "$k" "$policy"

steps=$((episodes * horizon))
echo "| workers | batching | round | env steps | wall s | env steps/s | policy ms/step | policy share | retries |"
echo "|---|---|---|---|---|---|---|---|---|"
for w in $workers; do
  for round in 1 2; do
    order=$batchings
    [ "$round" = 2 ] && order=$(echo "$batchings" | tr ' ' '\n' | tac | tr '\n' ' ')
    for sched in $order; do
      "$dtpipe" eval --policy "$policy" --task "$task" --episodes "$episodes" \
        --horizon "$horizon" --workers "$w" --target-rtg 10000 --batching "$sched" \
        --report "$work/eval-w$w-$sched.json" --overwrite >/dev/null
      "$py" - "$work/eval-w$w-$sched.json" "$sched" "$round" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t = r["throughput"]
print(f"| {r['workers']} | {sys.argv[2]} | {sys.argv[3]} | {t['env_steps']} | {t['wall_s']:.1f} | "
      f"{t['env_steps_per_s']:.0f} | {t['policy_ms_per_step']:.2f} | {100 * t['policy_share']:.1f}% | "
      f"{r['faults']['retries']} |")
PY
    done
  done
done
"$py" python/bench/env_steps.py --task "$task" --steps "$steps" --horizon "$horizon" --json \
  2>/dev/null >"$work/python.json"
"$py" - "$work/python.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
print(f"| plain Python, 1 process | - | - | {r['steps']} | {r['wall_s']:.1f} | {r['steps_per_s']:.0f} | - | - | - |")
PY
echo
echo "policy: small, K = $k; machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores, load average before the run: $load; binary $dtpipe"
