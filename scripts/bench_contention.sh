#!/usr/bin/env bash
# What the trainer's intra-op threads do when another process takes a core (a build, a simulator
# worker, a second training): the tch step of `cargo bench -p dtpipe-train --bench train_step`
# (small, random data, batch 256), K = 3 and 20, 1 and 2 threads, alone and beside one busy
# process, under libgomp's default wait policy (its threads spin between parallel regions) and
# under OMP_WAIT_POLICY=PASSIVE (they sleep). Each cell runs the two policies ABBA, so drift hits
# both alike; the busy process counts its loop iterations, so what the trainer takes from it is
# in the table too. Prints a Markdown table headed by the CPU.
# Usage: scripts/bench_contention.sh [WORK_DIR]
#   (STEPS=N timed steps alone, BUSY_STEPS=N beside the busy process, CONTEXTS="3 20", THREADS="1 2")
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
work=${1:-out/bench-contention}
steps=${STEPS:-8}
# Beside a busy process a spinning team can be many times slower: fewer steps keep the run short.
busy_steps=${BUSY_STEPS:-3}
contexts=${CONTEXTS:-"3 20"}
threads=${THREADS:-"1 2"}
mkdir -p "$work"
cargo bench -q -p dtpipe-train --bench train_step --no-run >&2
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
echo "CPU: $cpu ($(nproc) logical), load $(cut -d' ' -f1-3 /proc/loadavg) before the run"

# One busy Python loop; on SIGTERM it writes its iterations per second to the file given.
busy() {
  python3 - "$1" <<'PY' &
import signal, sys, time
t0, n = time.perf_counter(), 0
def stop(*_):
    open(sys.argv[1], "w").write(f"{n / (time.perf_counter() - t0):.0f}\n")
    sys.exit(0)
signal.signal(signal.SIGTERM, stop)
while True:
    n += 1
PY
  busy_pid=$!
}

# Alone, the busy loop's own rate: the reference for what a trainer beside it leaves it.
busy "$work/busy-alone"; sleep 5; kill -TERM "$busy_pid"; wait "$busy_pid" || true
alone_rate=$(cat "$work/busy-alone")

: >"$work/cells.jsonl"
for k in $contexts; do
  for t in $threads; do
    for load in none busy; do
      for policy in default passive passive default; do
        env_policy=()
        [ "$policy" = passive ] && env_policy=(OMP_WAIT_POLICY=PASSIVE)
        n=$steps warm=2
        [ "$load" = busy ] && { busy "$work/busy-rate"; sleep 0.5; n=$busy_steps warm=1; }
        line=$(env "${env_policy[@]}" cargo bench -q -p dtpipe-train --bench train_step -- \
          --preset small --context "$k" --threads "$t" --warmup "$warm" --steps "$n" --json |
          grep '^{')
        rate=null
        if [ "$load" = busy ]; then
          kill -TERM "$busy_pid"; wait "$busy_pid" || true
          rate=$(cat "$work/busy-rate")
        fi
        echo "{\"policy\": \"$policy\", \"load\": \"$load\", \"busy_rate\": $rate, \"step\": $line}" \
          >>"$work/cells.jsonl"
      done
    done
  done
done

python3 - "$work/cells.jsonl" "$alone_rate" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
alone = float(sys.argv[2])
cells = {}
for r in rows:
    s = r["step"]
    cells.setdefault((s["context"], s["threads"], r["load"], r["policy"]), []).append(r)
print("| K | threads | beside | wait policy | s/step | samples/s | busy loop keeps |")
print("|---:|---:|---|---|---:|---:|---:|")
for (k, t, load, policy), rs in sorted(cells.items(), key=lambda x: (x[0][0], x[0][1], x[0][2] != "none", x[0][3])):
    s = statistics.mean(r["step"]["s_per_step"] for r in rs)
    keeps = "–" if load == "none" else f"{statistics.mean(r['busy_rate'] for r in rs) / alone:.0%}"
    beside = "nothing" if load == "none" else "1 busy process"
    print(f"| {k} | {t} | {beside} | {policy} | {s:.3f} | {256 / s:.0f} | {keeps} |")
PY
