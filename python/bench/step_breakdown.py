"""Where one evaluation env step goes: a whole `dtpipe eval` step (1 worker) beside plain
robosuite and our worker's step, part by part, all on the same episodes, in one run on the same
machine.

    .venv/bin/python python/bench/step_breakdown.py [--task lift] [--episodes 6] [--horizon 100]

First a `dtpipe eval --workers 1` of a tiny DT-3 (`--episodes` episodes) runs with its worker
tracing (`DTPIPE_SIM_TRACE`): each reset's seed, each step's action and the seconds each request
took inside the worker. Then plain robosuite and our worker replay exactly those episodes (same
reset seeds, same actions), alternating episode by episode. Rows (ms per env step, medians over
episodes, each episode's reset spread over its steps):

- `plain robosuite`: an env built from the same env_args as the worker's (the worker's own
  builder: `robosuite.make` with them), `env.reset()` then `env.step(action)` and nothing else;
  its obs are robosuite's own step dict.
- `our worker` (the evaluation's requests: `op_reset` asked for the obs only, then `op_step`
  asked for obs, reward, success and done) and its parts: the episode's `reset`; `env.step`;
  `sim.forward` (the obs must be those of the final state, as robomimic's datasets hold); the
  obs recompute (two forced observable updates and the dict of arrays); `reward` and `success`
  (both recomputed from the final state); then encoding the reply as the worker's framing does
  (protocol 2: JSON, then the obs as float64).
- Beside it, not part of its total: what only a collection's full reply adds (the flattened sim
  `state` and the `gripper_action`), and protocol 1's encoding of that full reply (every float
  as JSON text), for comparison with the encoding above.
- `dtpipe eval, 1 worker`: the evaluation's `wall_s / env_steps`, and its parts: the requests'
  time inside the served worker (its trace: resets, their `info`, steps), the policy (the
  report's), and the rest: pipe, framing, JSON on both sides, Rust's threads and the wait.

With `--no-eval`, the loops replay uniform random actions instead and the eval rows are left out.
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

from dtpipe_sim.worker import pin_blas_kernels  # noqa: E402

pin_blas_kernels()  # the served worker's BLAS kernels for the in-process loops too


def run_traced_eval(args):
    """`dtpipe eval --workers 1` of a tiny DT-3 with its worker tracing: the report's throughput
    and the worker's trace (one entry per request)."""
    from dtpipe_cli import DTPIPE, lift_policy

    work = Path(tempfile.mkdtemp(prefix="bench-step-"))
    policy = lift_policy(work)
    report = work / "eval.json"
    traces = work / "trace"
    traces.mkdir()
    subprocess.run([DTPIPE, "eval", "--policy", str(policy), "--episodes", str(args.episodes),
                    "--workers", "1", "--horizon", str(args.horizon), "--seed", "9",
                    "--report", str(report)], check=True, stdout=subprocess.DEVNULL,
                   env={**os.environ, "DTPIPE_LOG": "warn", "DTPIPE_SIM_TRACE": str(traces)})
    (trace_file,) = traces.glob("trace-*.json")  # one worker, never restarted
    return json.loads(report.read_text())["throughput"], json.loads(trace_file.read_text())


def episodes_of(trace):
    """The traced episodes: (reset seed, [actions]) in the order they ran."""
    episodes = []
    for entry in trace:
        if entry["op"] == "reset":
            episodes.append((entry["seed"], []))
        elif entry["op"] == "step":
            episodes[-1][1].append(entry["action"])
    return [e for e in episodes if e[1]]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="lift", choices=["lift", "can"])
    p.add_argument("--episodes", type=int, default=6, help="episodes per loop (each alternates)")
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--no-eval", action="store_true",
                   help="replay random actions and leave out the dtpipe eval rows")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    import numpy as np

    from dtpipe_sim.worker import SimWorker, encode_response

    throughput, trace = (None, None) if args.no_eval else run_traced_eval(args)

    worker = SimWorker()
    worker.op_make({"task": args.task})
    plain, _ = SimWorker._build(worker.env_args)
    action_dim = int(worker.env.action_dim)
    if trace is None:
        rng = np.random.default_rng(0)
        episodes = [(2**31 + 100 + e, rng.uniform(-1.0, 1.0, (args.horizon, action_dim)))
                    for e in range(args.episodes)]
    else:
        episodes = [(seed, np.asarray(actions)) for seed, actions in episodes_of(trace)]
    # One-time costs (first reset and step) out of the timing.
    eval_step = ["obs", "reward", "success", "done"]
    worker.op_reset({"seed": episodes[0][0], "reply": ["obs"]})
    worker.op_step({"action": [0.0] * action_dim, "reply": eval_step})
    plain.reset()
    plain.step(np.zeros(int(plain.action_dim)))

    parts = ["reset", "env.step", "sim.forward", "obs recompute", "reward", "success",
             "encode (protocol 2)"]
    beside = ["collection only: state, gripper_action", "protocol 1: JSON of the full reply"]
    per_episode = {k: [] for k in ["plain robosuite", "our worker", *parts, *beside]}
    env = worker.env
    for seed, actions in episodes:
        steps = len(actions)
        # Plain robosuite.
        plain.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        t0 = time.perf_counter()
        plain.reset()
        for a in actions:
            plain.step(a)
        per_episode["plain robosuite"].append((time.perf_counter() - t0) / steps)
        # Our worker's step, part by part (the body of SimWorker.op_step, timed).
        acc = dict.fromkeys(parts + beside, 0.0)
        t = time.perf_counter()
        worker.op_reset({"seed": seed, "reply": ["obs"]})
        acc["reset"] = time.perf_counter() - t
        for a in actions:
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
            encode_response({"ok": True, "obs": obs, "reward": reward, "success": success,
                             "done": False})
            t6 = time.perf_counter()
            state, grip = worker._state(), worker._gripper_action()
            t7 = time.perf_counter()
            full = {"ok": True, "obs": {k: v.tolist() for k, v in obs.items()}, "reward": reward,
                    "success": success, "done": False, "state": state.tolist(),
                    "gripper_action": grip.tolist()}
            t8 = time.perf_counter()
            json.dumps(full, allow_nan=False, separators=(",", ":")).encode("utf-8")
            t9 = time.perf_counter()
            for k, (x, y) in zip(parts[1:], [(t, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5),
                                          (t5, t6)]):
                acc[k] += y - x
            acc[beside[0]] += t7 - t6
            # protocol 1 built lists (the conversion) and printed them
            acc[beside[1]] += t9 - t7
        per_episode["our worker"].append(sum(acc[k] for k in parts) / steps)
        for k in parts + beside:
            per_episode[k].append(acc[k] / steps)

    ms = {k: 1e3 * statistics.median(v) for k, v in per_episode.items()}
    eval_row = None
    if throughput is not None:
        env_steps = throughput["env_steps"]
        served = {op: 1e3 * sum(e["s"] for e in trace if e["op"] == op) / env_steps
                  for op in ("reset", "info", "step")}
        eval_row = {"ms_per_step": 1e3 * throughput["wall_s"] / env_steps,
                    "policy_ms": throughput["policy_ms_per_step"], "served_ms": served}

    total_steps = sum(len(a) for _, a in episodes)
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical), load {os.getloadavg()[0]:.2f}; "
          f"{args.task}, {len(episodes)} episodes, {total_steps} steps per loop "
          f"({'the eval' if trace else 'random'}'s actions)\n")
    print("| row | ms/step | × plain |")
    print("|---|---:|---:|")
    base = ms["plain robosuite"]
    for k in ["plain robosuite", "our worker"]:
        print(f"| {k} | {ms[k]:.2f} | {ms[k] / base:.2f} |")
    for k in parts:
        print(f"| &nbsp;&nbsp;{k} | {ms[k]:.2f} | {ms[k] / base:.2f} |")
    for k in beside:
        print(f"| ({k}) | {ms[k]:.2f} | {ms[k] / base:.2f} |")
    if eval_row:
        served = eval_row["served_ms"]
        rest = eval_row["ms_per_step"] - sum(served.values()) - eval_row["policy_ms"]
        rows = [("dtpipe eval, 1 worker", eval_row["ms_per_step"], ""),
                ("served worker: reset", served["reset"], "&nbsp;&nbsp;"),
                ("served worker: info", served["info"], "&nbsp;&nbsp;"),
                ("served worker: step", served["step"], "&nbsp;&nbsp;"),
                ("policy", eval_row["policy_ms"], "&nbsp;&nbsp;"),
                ("rest: pipe, framing, decoding, Rust threads, wait", rest, "&nbsp;&nbsp;")]
        for name, v, indent in rows:
            print(f"| {indent}{name} | {v:.2f} | {v / base:.2f} |")
    if args.json:
        print(json.dumps({"cpu": cpu_name(), "ms": ms, "eval": eval_row}))


if __name__ == "__main__":
    main()
