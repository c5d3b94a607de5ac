#!/usr/bin/env bash
# Inference latency of an exported policy (release build, CPU): one `act` (batch 1) and one
# `act_batch` on 8 episodes whose contexts are full (K tokens), for Lift-shaped GMM policies of
# the `small` and `large` presets at K = 3 and 20, with random weights:
#   - tract, the dtpipe-runtime step (fixed-shape plan per batch size, sampling included),
#   - onnxruntime on the same ONNX files (python/bench/ort_latency.py, the project venv's
#     onnxruntime from python/requirements.txt), the forward pass,
#   - the trainer's tch forward pass (libtorch), eval mode, no grad,
# each at 1 and 2 threads (tract: tract's own matmul threads; onnxruntime: intra-op threads;
# tch: libtorch intra-op threads). Rounds alternate which runs first; the table has each cell's
# best per-round median. Prints one Markdown table and whether the speed targets were met.
# Usage: scripts/bench_runtime.sh [WORK_DIR]   (ROUNDS=N, ITERS=N, THREADS="1 2")
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench-runtime}
mkdir -p "$work"
work=$(cd "$work" && pwd) # cargo bench runs the bench in the crate's directory
rounds=${ROUNDS:-3}
iters=${ITERS:-200}
threads=${THREADS:-"1 2"}
threads_csv=$(echo "$threads" | tr ' ' ',')
mkdir -p "$work/models"

# The project venv, found as scripts/setup.sh names it.
cache=${DTPIPE_CACHE:-$HOME/.cache/dtpipe}
py="$cache/venv-$(sha256sum python/requirements.txt | cut -c1-16)/bin/python"
[ -x "$py" ] || py=.venv/bin/python
"$py" -c 'import onnxruntime' 2>/dev/null || {
  echo "no onnxruntime in $py: run bash scripts/setup.sh" >&2
  exit 1
}

bench=(cargo bench -q -p dtpipe-runtime --features bench-tch --bench latency --)
cargo bench -p dtpipe-runtime --features bench-tch --bench latency --no-run >&2
"${bench[@]}" --preset small,large --context 3,20 --threads 1 --iters 1 --warmup 0 \
  --write-models "$work/models" >/dev/null

: >"$work/latency.jsonl"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg), $(nproc) CPUs" >&2
for round in $(seq "$rounds"); do
  rust() {
    "${bench[@]}" --threads "$threads_csv" --iters "$iters" --warmup 20 --json >>"$work/latency.jsonl"
  }
  ort() {
    # shellcheck disable=SC2086
    "$py" python/bench/ort_latency.py "$work"/models/*.onnx --batch 1 8 --threads $threads \
      --iters "$iters" --warmup 20 --json >>"$work/latency.jsonl"
  }
  if [ $((round % 2)) = 1 ]; then rust; ort; else ort; rust; fi
  echo "round $round done, load average $(cut -d' ' -f1-3 /proc/loadavg)" >&2
done

python3 - "$work/latency.jsonl" <<'PY'
import json, re, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip().startswith("{")]
best = {}
for r in rows:
    preset = r.get("preset") or re.match(r"(\w+)-k\d+", r["model"]).group(1)
    key = (preset, r["context"], r["threads"], r["batch"])
    cell = best.setdefault(key, {})
    fw = r["framework"]
    cell[fw] = min(cell.get(fw, float("inf")), r["ms"])
    cell.setdefault("rounds", {}).setdefault(fw, 0)
    cell["rounds"][fw] += 1
order = sorted(best, key=lambda k: ({"small": 0, "large": 1}.get(k[0], 2), k[1], k[2], k[3]))
print("| config | threads | batch | tract ms | onnxruntime ms | tch ms | tract / onnxruntime |")
print("|---|---:|---:|---:|---:|---:|---:|")
for key in order:
    c = best[key]
    t, o, p = c.get("tract"), c.get("onnxruntime"), c.get("tch")
    fmt = lambda v: "—" if v is None else f"{v:.3f}"
    ratio = "—" if t is None or o is None else f"{t / o:.2f}"
    print(f"| {key[0]} K={key[1]} | {key[2]} | {key[3]} | {fmt(t)} | {fmt(o)} | {fmt(p)} | {ratio} |")
rounds = min(n for c in best.values() for n in c["rounds"].values())
print(f"\nbest per-round median of {rounds} round(s) per cell")
ratios = [best[k]["tract"] / best[k]["onnxruntime"] for k in order
          if k[3] == 8 and "tract" in best[k] and "onnxruntime" in best[k]]
if ratios:
    worst = max(ratios)
    print(f"target tract within 1.2x of onnxruntime at batch 8: worst ratio {worst:.2f} "
          f"({'met' if worst <= 1.2 else 'not met'})")
steps = [best[k]["tract"] for k in order if k[:2] == ("small", 20) and k[3] == 8 and "tract" in best[k]]
if steps:
    fastest = min(steps)
    print(f"target 8-env policy step (small K=20) under 2 ms: {fastest:.2f} ms at best "
          f"({'met' if fastest < 2 else 'not met'})")
PY
