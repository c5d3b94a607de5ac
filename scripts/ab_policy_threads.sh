#!/usr/bin/env bash
# A/B of `dtpipe eval --policy-threads 1` against `--policy-threads 2` (release build): env
# steps/s with the small K = 20 policy of scripts/bench_eval.sh (16 episodes x 100 steps, a
# target no episode reaches, so every row steps the same number of times), for each worker
# count. Each round runs the two settings ABBA, and a round's ratio is computed within it, so
# the machine's own drift (which on a small shared machine moves more than the settings do)
# hits both sides alike. Prints a Markdown table headed by the CPU.
# Usage: scripts/ab_policy_threads.sh [WORK_DIR]
#   (ROUNDS=N, default 4; WORKERS="1 2"; EPISODES=N; HORIZON=N; DTPIPE_BIN=PATH, default
#    target/release/dtpipe, built if missing)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/ab-policy-threads}
rounds=${ROUNDS:-4}
workers=${WORKERS:-"1 2"}
episodes=${EPISODES:-16}
horizon=${HORIZON:-100}
dtpipe=${DTPIPE_BIN:-target/release/dtpipe}
policy=out/bench-eval/policy-k20.onnx
mkdir -p "$work"
export DTPIPE_LOG=warn
[ -x "$dtpipe" ] || cargo build --release --bin dtpipe >&2
if [ ! -f "$policy" ]; then
  # bench_eval.sh makes the policy; one tiny row is enough for that.
  DTPIPE_BIN=$dtpipe EPISODES=1 HORIZON=2 WORKERS=1 BATCHING=lockstep bash scripts/bench_eval.sh >&2
fi
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
echo "CPU: $cpu ($(nproc) logical), load $(cut -d' ' -f1-3 /proc/loadavg) before the run"

: >"$work/runs.jsonl"
for round in $(seq "$rounds"); do
  for w in $workers; do
    for t in 1 2 2 1; do
      report=$work/w$w-t$t.json
      "$dtpipe" eval --policy "$policy" --task lift --episodes "$episodes" --horizon "$horizon" \
        --workers "$w" --policy-threads "$t" --target-rtg 10000 --report "$report" \
        --overwrite >/dev/null
      python3 - "$report" "$round" "$t" >>"$work/runs.jsonl" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t = r["throughput"]
print(json.dumps({"round": int(sys.argv[2]), "workers": r["workers"], "threads": int(sys.argv[3]),
                  "steps_per_s": t["env_steps_per_s"], "policy_share": t["policy_share"]}))
PY
    done
  done
done

python3 - "$work/runs.jsonl" <<'PY'
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
print("| workers | policy threads | runs | env steps/s (median) | min | max | policy share (median) |")
print("|---:|---:|---:|---:|---:|---:|---:|")
for w in sorted({r["workers"] for r in runs}):
    for t in (1, 2):
        rs = [r for r in runs if r["workers"] == w and r["threads"] == t]
        v = [r["steps_per_s"] for r in rs]
        share = statistics.median(r["policy_share"] for r in rs)
        print(f"| {w} | {t} | {len(v)} | {statistics.median(v):.1f} | {min(v):.1f} | {max(v):.1f} | {100 * share:.1f}% |")
print()
print("| workers | threads 1 / threads 2, per round | median |")
print("|---:|---|---:|")
for w in sorted({r["workers"] for r in runs}):
    ratios = []
    for rnd in sorted({r["round"] for r in runs}):
        mean = lambda t: statistics.mean(r["steps_per_s"] for r in runs
                                         if r["workers"] == w and r["round"] == rnd and r["threads"] == t)
        ratios.append(mean(1) / mean(2))
    print(f"| {w} | {', '.join(f'{x:.3f}' for x in ratios)} | {statistics.median(ratios):.3f} |")
PY
