#!/usr/bin/env bash
# Before/after of the token rule (`dtpipe preprocess --prev-action episode | window`), everything
# else equal: the pilot's small collected Lift-All (PH 40 + MH 60 + MG 300 demos, collection seeds
# 101–103, as scripts/pilot_lift.sh collects it; reused when present) is preprocessed once per
# rule (K = 3), a `small` DT-3 (GMM) is trained on each with the same schedule and training seed,
# the last checkpoint of each is exported, and each policy is evaluated in robosuite Lift on the
# same 100 starts (eval seed 0, horizon 200, target p95, actions sampled, 2 workers). The runtime
# reads each policy's rule from its metadata, so each is evaluated with the rule it was trained
# with. Writes results/token-rule/{eval-episode.json, eval-window.json, results.md}.
#
# Usage: scripts/ab_token_rule.sh [WORK_DIR]   (STEPS=N, EPISODES=N, DTPIPE=path to a binary)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/pilot-lift}
steps=${STEPS:-3000}
episodes=${EPISODES:-100}
results=results/token-rule
mkdir -p "$work" "$results"
export DTPIPE_LOG=warn
say() { printf '\n== %s\n' "$*" >&2; }

bash scripts/setup.sh >&2
if [ -z "${DTPIPE:-}" ]; then
  cargo build --release --bin dtpipe >&2
  DTPIPE=target/release/dtpipe
fi
dtpipe=$DTPIPE

say "collect: Lift PH 40, MH 60, MG 300 (the pilot's data)"
for spec in ph:40:101 mh:60:102 mg:300:103; do
  IFS=: read -r tier n seed <<<"$spec"
  [ -f "$work/$tier.hdf5" ] || "$dtpipe" collect --task lift --tier "$tier" --episodes "$n" \
    --seed "$seed" --workers 2 --output "$work/$tier.hdf5"
done

for rule in episode window; do
  data="$work/lift-all-k3-$rule"
  run="$work/runs/dt3-$rule-$steps"
  say "preprocess ($rule), train DT-3 ($steps steps), export, eval ($episodes episodes)"
  [ -f "$data/manifest.json" ] || "$dtpipe" preprocess --input ph="$work/ph.hdf5" \
    --input mh="$work/mh.hdf5" --input mg="$work/mg.hdf5" --output "$data" --context 3 \
    --prev-action "$rule"
  if [ -f "$run/checkpoints/last.safetensors" ]; then
    # Finished runs stop at once; an interrupted one continues bit for bit.
    "$dtpipe" train --data "$data" --out "$run" --resume --steps "$steps"
  else
    "$dtpipe" train --data "$data" --out "$run" --method dt --context 3 --preset small \
      --steps "$steps" --batch 256 --warmup-steps 500 --eval-every 250 --seed 0 --overwrite
  fi
  "$dtpipe" export-onnx --run "$run" --checkpoint last --output "$work/dt3-$rule.onnx" --overwrite
  "$dtpipe" eval --policy "$work/dt3-$rule.onnx" --task lift --episodes "$episodes" --workers 2 \
    --horizon 200 --seed 0 --target-rtg p95 --report "$results/eval-$rule.json" --overwrite
done

say "table"
build="$("$dtpipe" --version), binary $dtpipe, commit $(git rev-parse --short HEAD)"
.venv/bin/python - "$results" "$steps" "$build" <<'EOF' | tee "$results/results.md"
import json, sys
from pathlib import Path
results, steps, build = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
print("# Token rule: DT-3 trained and evaluated with `episode` vs `window`\n")
print(f"Made by `STEPS={steps} bash scripts/ab_token_rule.sh`. Data: Lift PH 40 + MH 60 + MG 300")
print("demos collected by dtpipe's scripted operators (seeds 101-103). `small` DT-3, GMM head,")
print(f"{steps} steps, batch 256, warmup 500, lr 5e-4 constant, training seed 0, last checkpoint.")
print("Evaluation: robosuite Lift, eval seed 0 (the same starts for both), horizon 200, target p95,")
print("actions sampled; each policy's runtime follows the rule it was trained with.")
print(f"Binary: {build}.\n")
print("| rule | policy's `prev_action` | success | rate | 95% Wilson | mean return | p95 target |")
print("|---|---|---|---|---|---|---|")
for rule in ["episode", "window"]:
    report = json.loads((results / f"eval-{rule}.json").read_text())
    r = report["results"][0]
    lo, hi = r["success_ci95"]
    print(f"| {rule} | {report['policy']['prev_action']} | {r['successes']}/{r['finished']} | "
          f"{100 * r['success_rate']:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}]% | "
          f"{r['mean_return']:.1f} | {r['target_rtg']:.0f} |")
EOF
