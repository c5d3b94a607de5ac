#!/usr/bin/env bash
# The main job end to end on the embedded default: a small Lift-like "All" set (PH + MH + MG) from
# dtpipe's synthetic generator → `dtpipe preprocess` → `dtpipe inspect` → `dtpipe train` (a short
# DT-20 and a naive-BC run on CPU). Output under out/demo/. Later stages (export, eval) join this
# script as they land.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
say() { printf '\n== %s\n' "$*"; }

say "set-up (idempotent)"
bash scripts/setup.sh
say "build"
cargo build --bin dtpipe
dtpipe=target/debug/dtpipe
out=out/demo
mkdir -p "$out"

say "demonstrations: synthetic Lift-like PH (40), MH (60), MG (150) in robomimic's HDF5 layout"
$dtpipe synth --tier ph --demos 40 --seed 1 --output "$out/lift_ph.hdf5" --overwrite
$dtpipe synth --tier mh --demos 60 --seed 2 --output "$out/lift_mh.hdf5" --overwrite
$dtpipe synth --tier mg --demos 150 --seed 3 --output "$out/lift_mg.hdf5" --overwrite
$dtpipe inspect "$out/lift_mh.hdf5"

say "preprocess: HDF5 → Parquet steps + windows for K = 1, 3, 10, 20"
$dtpipe preprocess \
  --input ph="$out/lift_ph.hdf5" --input mh="$out/lift_mh.hdf5" --input mg="$out/lift_mg.hdf5" \
  --output "$out/lift-all" --context 1,3,10,20 --overwrite
$dtpipe inspect "$out/lift-all"

say "train: DT-20 (small preset, GMM head) and naive BC (K = 1, Gaussian head), a short CPU schedule"
$dtpipe train --data "$out/lift-all" --out "$out/runs/dt20" --method dt --context 20 --preset small \
  --steps 150 --warmup-steps 50 --eval-every 50 --overwrite
$dtpipe train --data "$out/lift-all" --out "$out/runs/bc" --method bc --preset small \
  --steps 150 --warmup-steps 50 --eval-every 50 --overwrite
say "done: dataset in $out/lift-all, runs in $out/runs (config.json, checkpoints/, metrics.jsonl, loss.png)"
