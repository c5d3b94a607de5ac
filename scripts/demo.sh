#!/usr/bin/env bash
# The main job end to end on the embedded default: a small Lift "All" set (PH + MH + MG) collected
# in robosuite with dtpipe's scripted operators → `dtpipe preprocess` → `dtpipe train` (a short
# DT-3 and naive-BC run on CPU) → `dtpipe export-onnx` → `dtpipe eval` (10 episodes each in
# robosuite), ending with both eval tables. Output under out/demo/. About 10 minutes on a 2-core
# machine after the one-time set-up and build.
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

say "train: DT-3 (small preset, GMM head) and naive BC (K = 1, Gaussian head), 600 CPU steps each"
$dtpipe train --data "$out/lift-all" --out "$out/runs/dt3" --method dt --context 3 --preset small \
  --steps 600 --warmup-steps 100 --eval-every 100 --overwrite
$dtpipe train --data "$out/lift-all" --out "$out/runs/bc" --method bc --preset small \
  --steps 600 --warmup-steps 100 --eval-every 100 --overwrite

say "export-onnx: each run's best checkpoint, verified against tch with tract"
$dtpipe export-onnx --run "$out/runs/dt3" --output "$out/dt3.onnx" --overwrite
$dtpipe export-onnx --run "$out/runs/bc" --output "$out/bc.onnx" --overwrite

say "eval: 10 episodes each in robosuite Lift (horizon 200, 2 env workers, DT conditioned on p95)"
$dtpipe eval --policy "$out/bc.onnx" --task lift --episodes 10 --workers 2 --report "$out/eval-bc.json" --overwrite
$dtpipe eval --policy "$out/dt3.onnx" --task lift --episodes 10 --workers 2 --report "$out/eval-dt3.json" --overwrite
say "done in $(( $(date +%s) - started )) s: data in $out/lift-all, runs in $out/runs, policies $out/*.onnx, reports $out/eval-*.json"
echo "A smoke run of the whole path on a tiny data set and schedule, not a trained policy: see README \"Pilot\" for a longer run."
