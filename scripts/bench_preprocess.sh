#!/usr/bin/env bash
# Benchmark of `dtpipe preprocess` (release build): a Lift-MG-sized file (1500 demos x 150 steps,
# 19-dim obs) for each context length alone and for K = 1,3,10,20 together, and a Lift-All-sized
# job (PH 200 + MH 300 + MG 1500 demos). Prints a Markdown table: wall time, steps/s, MB written,
# MB/s and peak RSS (GNU time). Usage: scripts/bench_preprocess.sh [WORK_DIR]
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench}
mkdir -p "$work"
cargo build --release --bin dtpipe >&2
dtpipe=target/release/dtpipe
export DTPIPE_LOG=warn

for spec in "mg 1500 3" "ph 200 1" "mh 300 2"; do
  set -- $spec
  [ -f "$work/lift_$1.hdf5" ] || $dtpipe synth --tier "$1" --demos "$2" --seed "$3" --output "$work/lift_$1.hdf5"
done

printf '| job | K | steps | wall (s) | steps/s | written (MB) | MB/s | peak RSS (MB) |\n'
printf '|---|---|---:|---:|---:|---:|---:|---:|\n'
run() { # name, contexts, inputs...
  local name=$1 contexts=$2
  shift 2
  local out="$work/ds-$name-$contexts"
  local args=()
  for input in "$@"; do args+=(--input "$input"); done
  rm -rf "$out"
  /usr/bin/time -f '%e %M' -o "$work/time.txt" \
    $dtpipe preprocess "${args[@]}" --output "$out" --context "$contexts" >/dev/null
  read -r wall rss_kb <"$work/time.txt"
  local steps bytes
  steps=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['counts']['steps'])" "$out/manifest.json")
  bytes=$(du -sb "$out" | cut -f1)
  python3 - "$name" "$contexts" "$steps" "$wall" "$bytes" "$rss_kb" <<'PY'
import sys
name, k, steps, wall, nbytes, rss = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
mb = nbytes / 1e6
print(f"| {name} | {k} | {steps} | {wall:.2f} | {steps / wall:,.0f} | {mb:.1f} | {mb / wall:.0f} | {rss / 1024:.0f} |")
PY
  rm -rf "$out"
}
for k in 1 3 10 20; do run lift-mg "$k" "$work/lift_mg.hdf5"; done
run lift-mg 1,3,10,20 "$work/lift_mg.hdf5"
run lift-all 1,3,10,20 "ph=$work/lift_ph.hdf5" "mh=$work/lift_mh.hdf5" "mg=$work/lift_mg.hdf5"
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" >&2
