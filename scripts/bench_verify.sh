#!/usr/bin/env bash
# What checking a dataset's shards against its manifest costs, on a Lift-All-sized set (PH 200 +
# MH 300 + MG 1500 demos from `dtpipe synth`, windows for K = 1, 3, 10, 20, as
# scripts/bench_preprocess.sh makes it): `dtpipe inspect --verify` over every shard, and a
# one-step `tiny` K = 20 training run with the check (it hashes the steps and k=20 shards beside
# the data plan) and with --no-verify, alternating, ROUNDS times. Prints a table naming the CPU.
#
# Usage: scripts/bench_verify.sh [WORK_DIR]   (ROUNDS=N, DTPIPE=path to a binary)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench-verify}
rounds=${ROUNDS:-3}
mkdir -p "$work"
export DTPIPE_LOG=warn
if [ -z "${DTPIPE:-}" ]; then
  bash scripts/setup.sh >&2
  cargo build --release --bin dtpipe >&2
  DTPIPE=target/release/dtpipe
fi
dtpipe=$DTPIPE

for spec in ph:200:1 mh:300:2 mg:1500:3; do
  IFS=: read -r tier n seed <<<"$spec"
  [ -f "$work/lift_$tier.hdf5" ] || "$dtpipe" synth --tier "$tier" --demos "$n" --seed "$seed" \
    --output "$work/lift_$tier.hdf5" >&2
done
[ -f "$work/lift-all/manifest.json" ] || "$dtpipe" preprocess --input ph="$work/lift_ph.hdf5" \
  --input mh="$work/lift_mh.hdf5" --input mg="$work/lift_mg.hdf5" --output "$work/lift-all" \
  --context 1,3,10,20 >&2

seconds() {
  local t0=$EPOCHREALTIME
  "$@" >/dev/null 2>&1
  awk -v a="$t0" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.2f", b - a }'
}
train() {
  "$dtpipe" train --data "$work/lift-all" --out "$work/run" --preset tiny --context 20 --steps 1 \
    --batch 16 --warmup-steps 1 --eval-every 1 --threads 1 --overwrite "$@"
}
bytes() { .venv/bin/python -c "
import json, sys
m = json.load(open(sys.argv[1]))
shards = m['steps']['shards'] + [s for w in m['windows'] for s in w['shards']]
k20 = m['steps']['shards'] + [s for w in m['windows'] if w['k'] == 20 for s in w['shards']]
print(len(shards), round(sum(s['bytes'] for s in shards) / 1e6, 1), len(k20), round(sum(s['bytes'] for s in k20) / 1e6, 1))
" "$work/lift-all/manifest.json"; }
read -r all_n all_mb k20_n k20_mb <<<"$(bytes)"

echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores; binary $dtpipe"
echo
echo "| round | inspect --verify ($all_n shards, $all_mb MB) s | train 1 step, verify ($k20_n shards, $k20_mb MB) s | train 1 step, --no-verify s |"
echo "|---:|---:|---:|---:|"
for r in $(seq 1 "$rounds"); do
  if [ $((r % 2)) = 1 ]; then
    a=$(seconds train); b=$(seconds train --no-verify)
  else
    b=$(seconds train --no-verify); a=$(seconds train)
  fi
  v=$(seconds "$dtpipe" inspect --verify "$work/lift-all")
  echo "| $r | $v | $a | $b |"
done
