"""Where one evaluation env step goes: plain robosuite beside our worker's step, part by part, and
beside a whole `dtpipe eval` step (1 worker), in one run on the same machine.

    .venv/bin/python python/bench/step_breakdown.py [--task lift] [--episodes 6] [--horizon 100]

Rows (ms per env step, medians over episodes; the plain and worker loops alternate episode by
episode, on the same reset seeds and the same uniform random actions):

- `plain robosuite`: an env built from the same env_args as the worker's (the worker's own
  builder: `robosuite.make` with them), `env.reset()` then `env.step(action)` and nothing else;
  its obs are robosuite's own step dict.
- `our worker` (`op_reset`, then `op_step` each step) and its parts: the episode's `reset`
  (`op_reset`, spread over its steps); `env.step`; `sim.forward` (the obs must be those of the final
  state, as robomimic's datasets hold); the obs recompute (two forced observable updates and the
  dict of lists); `reward` and `success` (both recomputed from the final state); the flattened
  sim `state` and the `gripper_action` (only collection needs them); then JSON-encoding the reply
  as the worker's framing does.
- `dtpipe eval, 1 worker`: a whole evaluation step seen from Rust (`wall_s / env_steps` of a
  `dtpipe eval --workers 1` run of the same episodes with a tiny DT-3 that never succeeds), and its
  policy part; what remains beyond the worker's own step is the pipe, JSON decoding in Rust and
  the lockstep wait.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "python" / "tests"))

from machine import cpu_name  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="lift", choices=["lift", "can"])
    p.add_argument("--episodes", type=int, default=6, help="episodes per loop (each alternates)")
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--no-eval", action="store_true", help="leave out the dtpipe eval row")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    import numpy as np

    from dtpipe_sim.worker import SimWorker

    worker = SimWorker()
    worker.op_make({"task": args.task})
    plain, _ = SimWorker._build(worker.env_args)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (args.episodes, args.horizon, int(worker.env.action_dim)))
    seeds = [2**31 + 100 + e for e in range(args.episodes)]
    # One-time costs (first reset and step) out of the timing.
    worker.op_reset({"seed": seeds[0]})
    worker.op_step({"action": [0.0] * int(worker.env.action_dim)})
    plain.reset()
    plain.step(np.zeros(int(plain.action_dim)))

    parts = ["reset", "env.step", "sim.forward", "obs recompute", "reward", "success", "state",
             "gripper_action", "JSON encode"]
    per_episode = {k: [] for k in ["plain robosuite", "our worker", *parts]}
    env = worker.env
    for e in range(args.episodes):
        # Plain robosuite.
        plain.rng.bit_generator.state = np.random.default_rng(seeds[e]).bit_generator.state
        t0 = time.perf_counter()
        plain.reset()
        for a in actions[e]:
            plain.step(a)
        per_episode["plain robosuite"].append((time.perf_counter() - t0) / args.horizon)
        # Our worker's step, part by part (the body of SimWorker.op_step, timed).
        acc = dict.fromkeys(parts, 0.0)
        t_all = time.perf_counter()
        worker.op_reset({"seed": seeds[e]})
        acc["reset"] = time.perf_counter() - t_all
        for a in actions[e]:
            t = time.perf_counter()
            env.step(a)
            t1 = time.perf_counter()
            env.sim.forward()
            t2 = time.perf_counter()
            obs = worker._obs()
            t3 = time.perf_counter()
            reward = float(env.reward())
            t4 = time.perf_counter()
            success = bool(env._check_success())
            t5 = time.perf_counter()
            state = worker._state()
            t6 = time.perf_counter()
            grip = worker._gripper_action()
            t7 = time.perf_counter()
            reply = {"ok": True, "obs": obs, "reward": reward, "success": success, "done": False,
                     "state": state, "gripper_action": grip}
            json.dumps(reply, allow_nan=False, separators=(",", ":")).encode("utf-8")
            t8 = time.perf_counter()
            for k, (x, y) in zip(parts[1:], [(t, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5),
                                          (t5, t6), (t6, t7), (t7, t8)]):
                acc[k] += y - x
        per_episode["our worker"].append((time.perf_counter() - t_all) / args.horizon)
        for k in parts:
            per_episode[k].append(acc[k] / args.horizon)

    ms = {k: 1e3 * statistics.median(v) for k, v in per_episode.items()}
    eval_row = None
    if not args.no_eval:
        from dtpipe_cli import DTPIPE, lift_policy

        work = Path(tempfile.mkdtemp(prefix="bench-step-"))
        policy = lift_policy(work)
        report = work / "eval.json"
        subprocess.run([DTPIPE, "eval", "--policy", str(policy), "--episodes", str(args.episodes),
                        "--workers", "1", "--horizon", str(args.horizon), "--seed", "9",
                        "--report", str(report)], check=True, stdout=subprocess.DEVNULL,
                       env={**os.environ, "DTPIPE_LOG": "warn"})
        t = json.loads(report.read_text())["throughput"]
        eval_row = {"ms_per_step": 1e3 * t["wall_s"] / t["env_steps"],
                    "policy_ms": t["policy_ms_per_step"]}

    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical), load {os.getloadavg()[0]:.2f}; "
          f"{args.task}, {args.episodes} episodes x {args.horizon} steps per loop\n")
    print("| row | ms/step | × plain |")
    print("|---|---:|---:|")
    base = ms["plain robosuite"]
    for k in ["plain robosuite", "our worker"]:
        print(f"| {k} | {ms[k]:.2f} | {ms[k] / base:.2f} |")
    for k in parts:
        print(f"| &nbsp;&nbsp;{k} | {ms[k]:.2f} | {ms[k] / base:.2f} |")
    if eval_row:
        rest = eval_row["ms_per_step"] - ms["our worker"] - eval_row["policy_ms"]
        print(f"| dtpipe eval, 1 worker | {eval_row['ms_per_step']:.2f} | {eval_row['ms_per_step'] / base:.2f} |")
        print(f"| &nbsp;&nbsp;policy | {eval_row['policy_ms']:.2f} | {eval_row['policy_ms'] / base:.2f} |")
        print(f"| &nbsp;&nbsp;rest: pipe, Rust decode, wait | {rest:.2f} | {rest / base:.2f} |")
    if args.json:
        print(json.dumps({"cpu": cpu_name(), "ms": ms, "eval": eval_row}))


if __name__ == "__main__":
    main()
