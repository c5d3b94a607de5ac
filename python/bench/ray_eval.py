"""Episodes per second of `dtpipe eval` on this machine against the same evaluation on a local
Ray cluster (`python -m dtpipe_sim.ray_eval`) with 1 and 2 shards running at once, and the time
Ray adds per episode; from those, a projection of a whole evaluation protocol on a cluster.

    .venv/bin/python python/bench/ray_eval.py [--episodes 8] [--horizon 200] [--rounds 2]

Rows, each run `--rounds` times in alternating order on the same episodes (the same policy,
seeds and horizon; every episode is one shard's or one run's, 1 env worker per shard):

- `local w1`, `local w2`: one `dtpipe eval` of all episodes with 1 and 2 env workers;
- `shards here x2`: the Ray row's two shards as two `dtpipe eval --episodes-range` processes side by
  side on this machine, no Ray: the same work as `ray x2`, so their difference is Ray's cost;
- `ray x1`, `ray x2`: the driver on a local 2-CPU cluster with at most 1 and 2 shards in flight.

The policy is a tiny DT-3 trained for 4 steps on 2 collected Lift demos: it never succeeds, so
every episode runs to the horizon and each row steps the same number of times (the protocol's
worst case per episode). The projection divides the protocol's episodes by the measured `ray x2`
rate times the node count: it assumes nodes like this one and linear scaling, which the
measurements here (one node) cannot show; it is stated as a projection.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "python" / "tests"))

from dtpipe_cli import DTPIPE, lift_policy  # noqa: E402
from dtpipe_sim.ray_eval import EvalSpec, LocalCluster, shard_ranges  # noqa: E402
from machine import cpu_name  # noqa: E402


def protocol_episodes(toml_path):
    """Most episodes `dtpipe experiment FILE` evaluates: per run, every curve point and up to
    three final checkpoints (best rollout, last, best validation), plus the RTG sweep."""
    exp = tomllib.loads(Path(toml_path).read_text())
    default_seeds = exp.get("seeds", [0])
    runs = sum(len(m.get("seeds", default_seeds)) for m in exp["method"])
    steps = exp["train"]["steps"]
    curve = exp.get("curve", {})
    points = steps // curve["every"] if curve else 0
    per_run = points * curve.get("episodes", 0) + 3 * exp["eval"]["episodes"]
    sweep = exp.get("sweep", {})
    n_targets = int(str(sweep.get("targets", "0:0:0")).split(":")[-1]) if sweep else 0
    return runs * per_run + n_targets * sweep.get("episodes", 0), runs


def timed(cmd, env):
    t = time.monotonic()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.monotonic() - t


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--nodes", type=int, default=10, help="cluster size of the projection")
    p.add_argument("--protocol", nargs="+", default=["pipelines/lift-all.toml"],
                   help="experiment files whose evaluations the projection covers")
    p.add_argument("--json", action="store_true", help="also print the raw timings as JSON")
    args = p.parse_args()

    env = {**os.environ, "DTPIPE_LOG": "warn", "MUJOCO_GL": "disable"}
    work = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    policy = lift_policy(work)
    n, h = args.episodes, args.horizon
    half = (n + 1) // 2
    flags = {"seed": 7, "horizon": h}
    spec = EvalSpec(episodes=n, workers=1, flags=flags)
    load_before = os.getloadavg()[0]
    rows = {k: [] for k in ["local w1", "local w2", "shards here x2", "ray x1", "ray x2"]}

    def local(workers):
        return timed(EvalSpec(episodes=n, workers=workers, flags=flags).command(
            DTPIPE, policy, (0, n), work / f"local-w{workers}.json") + ["--overwrite"], env)

    def shards_here():
        t = time.monotonic()
        procs = [subprocess.Popen(spec.command(DTPIPE, policy, r, work / f"here-{r[0]}.json") + ["--overwrite"],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for r in shard_ranges(n, half)]
        assert all(proc.wait() == 0 for proc in procs)
        return time.monotonic() - t

    with LocalCluster(num_cpus=2) as cluster:
        ray_env = {**cluster.env, **env}

        def on_ray(in_flight):
            return timed([sys.executable, "-m", "dtpipe_sim.ray_eval", "--address", cluster.address,
                          "--dtpipe", DTPIPE, "--policy", str(policy), "--episodes", str(n),
                          "--shard-size", str(half), "--workers-per-shard", "1",
                          "--max-in-flight", str(in_flight), "--seed", "7", "--horizon", str(h),
                          "--report", str(work / f"ray-{in_flight}.json"), "--overwrite"], ray_env)

        runs = [("local w1", lambda: local(1)), ("local w2", lambda: local(2)),
                ("shards here x2", shards_here), ("ray x1", lambda: on_ray(1)), ("ray x2", lambda: on_ray(2))]
        on_ray(2)  # Ray's first task on a fresh cluster starts its worker processes: not timed
        for r in range(args.rounds):
            for name, run in (runs if r % 2 == 0 else runs[::-1]):
                rows[name].append(run())
                print(f"round {r + 1}: {name} {rows[name][-1]:.1f} s", file=sys.stderr, flush=True)

    med = {k: statistics.median(v) for k, v in rows.items()}
    binary = os.path.relpath(DTPIPE, REPO) if Path(DTPIPE).is_relative_to(REPO) else DTPIPE
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical), load before {load_before:.2f}; binary {binary}")
    print(f"{n} episodes x {h} steps (every episode to the horizon), {args.rounds} rounds alternating; "
          "median wall time\n")
    print("| row | wall s | episodes/s | env steps/s |")
    print("|---|---:|---:|---:|")
    for k, s in med.items():
        print(f"| {k} | {s:.1f} | {n / s:.3f} | {n * h / s:.0f} |")
    overhead = (med["ray x2"] - med["shards here x2"]) / n
    print(f"\nRay's cost: {med['ray x2'] - med['shards here x2']:+.1f} s over {n} episodes in "
          f"2 shards ({overhead:+.2f} s per episode, {100 * overhead * n / med['shards here x2']:+.0f}%): "
          "the driver's connect, the policy through the object store, task scheduling and the merge.")
    rate = n / med["ray x2"]
    total, nruns = 0, 0
    for f in args.protocol:
        e, k = protocol_episodes(REPO / f)
        total += e
        nruns += k
    hours = total / (rate * args.nodes) / 3600
    print(f"\nProjection (not measured): {', '.join(args.protocol)} evaluate up to {total} episodes "
          f"({nruns} runs). At the `ray x2` rate of {rate:.3f} episodes/s per node like this one, "
          f"{args.nodes} such nodes would take about {hours:.2f} h of wall time, assuming linear "
          f"scaling and full-horizon episodes (successful episodes end earlier), against "
          f"{total / rate / 3600:.1f} h on this one machine.")
    if args.json:
        print(json.dumps({"cpu": cpu_name(), "episodes": n, "horizon": h, "rounds": rows}))


if __name__ == "__main__":
    main()
