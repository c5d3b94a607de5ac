#!/usr/bin/env bash
# The main job end to end on the embedded default: a small Lift "All" set (PH + MH + MG) collected
# in robosuite with dtpipe's scripted operators → `dtpipe preprocess` → `dtpipe train` (DT-3 and
# naive BC, 2000 CPU steps each) → `dtpipe export-onnx` → `dtpipe eval` (30 episodes each in
# robosuite, on the same starts), ending with both eval tables and one line comparing them.
# Output under out/demo/. Its wall time on a 2-core machine is in the README.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
say() { printf '\n== %s\n' "$*"; }
started=$(date +%s)

say "set-up (idempotent)"
bash scripts/setup.sh
say "build"
cargo build --bin dtpipe
dtpipe=target/debug/dtpipe
out=out/demo
mkdir -p "$out"

say "collect: Lift demonstrations in robomimic's HDF5 layout — PH 20, MH 30 (three skill levels), MG 60 (150-step machine rollouts)"
$dtpipe collect --task lift --tier ph --episodes 20 --seed 1 --workers 2 --output "$out/lift_ph.hdf5" --overwrite
$dtpipe collect --task lift --tier mh --episodes 30 --seed 2 --workers 2 --output "$out/lift_mh.hdf5" --overwrite
$dtpipe collect --task lift --tier mg --episodes 60 --seed 3 --workers 2 --output "$out/lift_mg.hdf5" --overwrite
$dtpipe inspect "$out/lift_mh.hdf5"

say "preprocess: HDF5 → Parquet steps + windows for K = 1, 3"
$dtpipe preprocess \
  --input ph="$out/lift_ph.hdf5" --input mh="$out/lift_mh.hdf5" --input mg="$out/lift_mg.hdf5" \
  --output "$out/lift-all" --context 1,3 --overwrite
$dtpipe inspect "$out/lift-all"

steps=2000
say "train: DT-3 (small preset, GMM head) and naive BC (K = 1, Gaussian head), $steps CPU steps each"
$dtpipe train --data "$out/lift-all" --out "$out/runs/dt3" --method dt --context 3 --preset small \
  --steps $steps --warmup-steps 500 --eval-every 250 --seed 0 --overwrite
$dtpipe train --data "$out/lift-all" --out "$out/runs/bc" --method bc --preset small \
  --steps $steps --warmup-steps 500 --eval-every 250 --seed 0 --overwrite

say "export-onnx: each run's last checkpoint, verified against tch with tract"
$dtpipe export-onnx --run "$out/runs/dt3" --checkpoint last --output "$out/dt3.onnx" --overwrite
$dtpipe export-onnx --run "$out/runs/bc" --checkpoint last --output "$out/bc.onnx" --overwrite

episodes=30
say "eval: $episodes episodes each in robosuite Lift on the same starts (eval seed 0, horizon 200, 2 env workers, DT conditioned on p95)"
$dtpipe eval --policy "$out/bc.onnx" --task lift --episodes $episodes --workers 2 --seed 0 \
  --report "$out/eval-bc.json" --overwrite
$dtpipe eval --policy "$out/dt3.onnx" --task lift --episodes $episodes --workers 2 --seed 0 \
  --report "$out/eval-dt3.json" --overwrite
say "done in $(( $(date +%s) - started )) s: data in $out/lift-all, runs in $out/runs, policies $out/*.onnx, reports $out/eval-*.json"
.venv/bin/python - "$out" "$steps" <<'EOF'
import json, sys
out, steps = sys.argv[1], sys.argv[2]
def line(name, path):
    r = json.load(open(f"{out}/{path}"))["results"][0]
    lo, hi = r["success_ci95"]
    return f"{name} {r['successes']}/{r['finished']} ({100 * r['success_rate']:.0f}%, 95% Wilson [{100 * lo:.0f}, {100 * hi:.0f}]%)"
print(f"Shown: on the same {json.load(open(f'{out}/eval-dt3.json'))['results'][0]['finished']} Lift starts, "
      f"{line('DT-3', 'eval-dt3.json')} against {line('naive BC', 'eval-bc.json')}, each trained "
      f"{steps} steps on 110 mixed-quality demos (one seed, a short schedule: see README for longer runs).")
EOF
