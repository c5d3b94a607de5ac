#!/usr/bin/env bash
# Pilot: does our collected data reproduce the seed paper's effect (DT beats BC on mixed data)?
# A small collected Lift-All (PH 40 + MH 60 + MG 300 demos, a fifth of robomimic's sizes) →
# preprocess (K = 1, 3) → naive BC (K = 1, Gaussian head) and DT-3 (GMM head), both the `small`
# preset, 3000 CPU steps, batch 256, warmup 500, lr/decay/clip at the trainer's defaults, seed 0
# → export-onnx (best validation checkpoint) → 200 evaluation episodes each (horizon 200, eval
# seed 0, DT conditioned on p95, actions sampled), 2 env workers.
# Prints both eval tables. Usage: scripts/pilot_lift.sh [WORK_DIR]   (STEPS=N, EPISODES=N)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/pilot-lift}
steps=${STEPS:-3000}
episodes=${EPISODES:-200}
mkdir -p "$work"
export DTPIPE_LOG=warn
say() { printf '\n== %s\n' "$*" >&2; }

bash scripts/setup.sh >&2
cargo build --release --bin dtpipe >&2
dtpipe=target/release/dtpipe

say "collect: Lift PH 40, MH 60, MG 300"
for spec in ph:40:101 mh:60:102 mg:300:103; do
  IFS=: read -r tier n seed <<<"$spec"
  [ -f "$work/$tier.hdf5" ] || "$dtpipe" collect --task lift --tier "$tier" --episodes "$n" \
    --seed "$seed" --workers 2 --output "$work/$tier.hdf5"
done

say "preprocess: Lift-All, K = 1, 3"
[ -d "$work/lift-all" ] || "$dtpipe" preprocess --input ph="$work/ph.hdf5" \
  --input mh="$work/mh.hdf5" --input mg="$work/mg.hdf5" --output "$work/lift-all" --context 1,3

for method in bc dt3; do
  case $method in
    bc) flags=(--method bc) ;;
    dt3) flags=(--method dt --context 3) ;;
  esac
  say "train $method: small, $steps steps"
  [ -f "$work/runs/$method/checkpoints/best.safetensors" ] || "$dtpipe" train \
    --data "$work/lift-all" --out "$work/runs/$method" "${flags[@]}" --preset small \
    --steps "$steps" --batch 256 --warmup-steps 500 --eval-every 250 --seed 0 --overwrite
  "$dtpipe" export-onnx --run "$work/runs/$method" --output "$work/$method.onnx" --overwrite
done

for method in bc dt3; do
  say "eval $method: $episodes episodes"
  "$dtpipe" eval --policy "$work/$method.onnx" --task lift --episodes "$episodes" --workers 2 \
    --horizon 200 --seed 0 --target-rtg p95 --report "$work/eval-$method.json" --overwrite
done
