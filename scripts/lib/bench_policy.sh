# Sourced by the evaluation benchmarks. make_bench_policy DTPIPE WORK TASK K POLICY: a `small`
# DT-K policy trained for 2 steps on 4 PH + 4 MG demos collected in WORK, exported to POLICY
# (skipped when POLICY exists). Its weights do not matter for speed, and a policy that never
# succeeds runs each episode to the horizon, so every row of a benchmark steps as often.
make_bench_policy() {
  local dtpipe=$1 work=$2 task=$3 k=$4 policy=$5
  [ -f "$policy" ] && return 0
  "$dtpipe" collect --task "$task" --tier ph --episodes 4 --output "$work/ph.hdf5" --overwrite >&2
  "$dtpipe" collect --task "$task" --tier mg --episodes 4 --output "$work/mg.hdf5" --overwrite >&2
  "$dtpipe" preprocess --input ph="$work/ph.hdf5" --input mg="$work/mg.hdf5" \
    --output "$work/data-k$k" --context "$k" --overwrite >&2
  "$dtpipe" train --data "$work/data-k$k" --out "$work/run-k$k" --preset small --context "$k" \
    --steps 2 --batch 16 --warmup-steps 1 --eval-every 2 --overwrite >&2
  "$dtpipe" export-onnx --run "$work/run-k$k" --output "$policy" >&2
}
