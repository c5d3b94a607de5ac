#!/usr/bin/env bash
# Success rates of the scripted collection controllers (crates/dtpipe-envs/src/controllers.rs),
# the ones `dtpipe collect` runs, measured with `dtpipe eval --scripted` in robosuite: one row per
# task and skill preset, with the 95% Wilson interval and the mean steps of successful episodes.
#
#   bash scripts/measure_controllers.sh [EPISODES] [WORKERS]     (default 50 episodes, 2 workers)
#   TASKS="lift" SKILLS="mg-1 mg-2" bash scripts/measure_controllers.sh 100
#
# Horizons as collection uses them: 150 steps for the mg presets, else 400 (Lift) / 800 (Can),
# and an episode stops at its first success. Eval seeds (from 2^31, eval seed 0) never overlap
# collection seeds, so these are fresh starts drawn the same way. Needs the set-up's venv.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=${1:-50}
workers=${2:-2}
tasks=${TASKS:-"lift can"}
skills=${SKILLS:-"ph mh-better mh-okay mh-worse mg-1 mg-2 mg-3 mg-4"}
export MUJOCO_GL=${MUJOCO_GL:-disable}

cargo build -q --release --bin dtpipe
dtpipe=target/release/dtpipe
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

echo "| task | skill | horizon | episodes | successes | success (95% CI) | mean steps to success |"
echo "|---|---|---:|---:|---:|---|---:|"
for task in $tasks; do
  for skill in $skills; do
    case "$skill:$task" in
      mg-*) horizon=150 ;;
      *:lift) horizon=400 ;;
      *:can) horizon=800 ;;
    esac
    report="$out/$task-$skill.json"
    DTPIPE_LOG=warn "$dtpipe" eval --scripted --task "$task" --skill "$skill" --episodes "$episodes" \
      --workers "$workers" --horizon "$horizon" --seed 0 --report "$report" >/dev/null
    python3 - "$report" "$task" "$skill" "$horizon" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))["results"][0]
lo, hi = r["success_ci95"]
steps = r["mean_steps_to_success"]
print(f"| {sys.argv[2]} | {sys.argv[3]} | {sys.argv[4]} | {r['finished']} | {r['successes']} | "
      f"{100 * r['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] | "
      f"{'-' if steps is None else f'{steps:.0f}'} |", flush=True)
PY
  done
done
