#!/usr/bin/env bash
# Benchmark of the trainer (release build, CPU):
#   1. step time of the tch trainer and of the same step in PyTorch eager (torch 2.13.0, fused
#      scaled-dot-product attention in both; the
#      bench venv of scripts/setup_bench_torch.sh), small and large, K = 3 and 20, batch 256,
#      each at 1 and 2 intra-op threads, on random data, one after the other on this machine;
#   2. a real `dtpipe train`'s samples/s and the share of step time it waits for data, on a
#      Lift-All-sized synthetic dataset (small, K = 3 and 20, each thread count).
# Prints Markdown tables, headed by the CPU. Usage: scripts/bench_train.sh [WORK_DIR]
#   (STEPS=N, ROUNDS=N, THREADS="1 2", PRESETS="small large", TORCH=0 for the tch rows alone)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench-train}
steps=${STEPS:-10}
threads=${THREADS:-"1 2"}
presets=${PRESETS:-"small large"}
torch_too=${TORCH:-1}
mkdir -p "$work"
export DTPIPE_LOG=warn

py=""
[ "$torch_too" = 1 ] && py=$(bash scripts/setup_bench_torch.sh)
cargo build --release --bin dtpipe >&2
cargo bench -p dtpipe-train --bench train_step --no-run >&2
threads_csv=$(echo "$threads" | tr ' ' ',')
threads_csv_reversed=$(echo "$threads" | tr ' ' '\n' | tac | paste -sd,)
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
echo "CPU: $cpu ($(nproc) logical), load $(cut -d' ' -f1-3 /proc/loadavg) before the run"

: >"$work/steps.jsonl"
# Rounds alternate which framework goes first; on a small shared machine a single run can be off
# by 10-20%, so the table reports each framework's best per-round median.
for round in $(seq "${ROUNDS:-3}"); do
  for preset in $presets; do
    for k in 3 20; do
      warm=3 n=$steps
      [ "$preset" = large ] && [ "$k" = 20 ] && { warm=2; n=$(( steps < 5 ? steps : 5 )); }
      # Odd rounds run the thread counts in the given order, even rounds in reverse.
      order=$threads_csv
      [ $((round % 2)) = 0 ] && order=$threads_csv_reversed
      tch() {
        cargo bench -q -p dtpipe-train --bench train_step -- --preset "$preset" --context "$k" \
          --threads "$order" --warmup "$warm" --steps "$n" --json >>"$work/steps.jsonl"
      }
      torch() {
        # shellcheck disable=SC2086
        "$py" python/bench/torch_train_step.py --sdpa --preset "$preset" --context "$k" \
          --threads $threads --warmup "$warm" --steps "$n" --json >>"$work/steps.jsonl"
      }
      if [ "$torch_too" != 1 ]; then tch
      elif [ $((round % 2)) = 1 ]; then tch; torch; else torch; tch; fi
    done
  done
done

python3 - "$work/steps.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip().startswith("{")]
by = {}
for r in rows:
    by.setdefault((r["preset"], r["context"], r["threads"]), {}).setdefault(r["framework"], []).append(r)
torch_too = any("pytorch-eager" in fw for fw in by.values())
if torch_too:
    print("| preset | K | threads | tch s/step | PyTorch s/step | tch samples/s | PyTorch samples/s | tch / PyTorch time | rounds |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
else:
    print("| preset | K | threads | tch s/step | tch samples/s | rounds |")
    print("|---|---:|---:|---:|---:|---:|")
for (preset, k, t), fw in sorted(by.items(), key=lambda x: (x[0][0] != "small", x[0][1], x[0][2])):
    if "tch" not in fw or (torch_too and "pytorch-eager" not in fw):
        continue
    a = min(r["s_per_step"] for r in fw["tch"])
    if not torch_too:
        print(f"| {preset} | {k} | {t} | {a:.3f} | {256 / a:.0f} | {len(fw['tch'])} |")
        continue
    b = min(r["s_per_step"] for r in fw["pytorch-eager"])
    print(f"| {preset} | {k} | {t} | {a:.3f} | {b:.3f} | {256 / a:.0f} | {256 / b:.0f} | {a / b:.2f} | {len(fw['tch'])} |")
PY

# A real `dtpipe train` (loader thread, validation, metrics) on a Lift-All-sized synthetic dataset
# (PH 200 + MH 300 + MG 1500 demos): samples/s and the share of step time spent waiting for data,
# at each thread count, K = 3 and 20.
dtpipe=target/release/dtpipe
for spec in "mg 1500 3" "ph 200 1" "mh 300 2"; do
  set -- $spec
  [ -f "$work/lift_$1.hdf5" ] || $dtpipe synth --tier "$1" --demos "$2" --seed "$3" --output "$work/lift_$1.hdf5"
done
[ -f "$work/lift-all-k3-20/manifest.json" ] || $dtpipe preprocess --input "$work/lift_ph.hdf5" \
  --input "$work/lift_mh.hdf5" --input "$work/lift_mg.hdf5" --output "$work/lift-all-k3-20" --context 3,20 >/dev/null
echo
echo "| run | samples/s | data wait |"
echo "|---|---:|---:|"
for k in 3 20; do
  for t in $threads; do
    rm -rf "$work/run-k$k-t$t"
    $dtpipe train --data "$work/lift-all-k3-20" --out "$work/run-k$k-t$t" --preset small --context "$k" \
      --steps $((steps * 3)) --log-every 5 --eval-every 100000 --threads "$t" >/dev/null
    python3 - "$work/run-k$k-t$t/metrics.jsonl" "$t" "$k" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])][1:]  # the first interval includes start-up
wait = sum(r["data_wait"] for r in rows) / len(rows)
sps = sum(r["samples_per_s"] for r in rows) / len(rows)
print(f"| dtpipe train, small, K={sys.argv[3]}, batch 256, {sys.argv[2]} thread(s) | {sps:.0f} | {100 * wait:.3f}% of step time |")
PY
  done
done
