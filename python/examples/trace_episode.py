"""Trace one episode of a dtpipe policy: where the end effector goes and which action it takes.

    .venv/bin/python python/examples/trace_episode.py policy.onnx [--mode] [--seed S] [--every N]

Prints every N-th step's translation action (the first three of OSC_POSE's deltas), the gripper
action (-1 open, 1 closed) and the end effector's position, then the last step. What it is for:
seeing how a policy fails (a stall, a missed grasp) where an evaluation report gives only the
episode's return. The env is the one `dtpipe eval` steps (robosuite from the policy's env_args,
dtpipe_sim's SimWorker in this process); the return-to-go is lowered as in `robosuite_loop.py`.
"""

import argparse

import numpy as np

import dtpipe_runtime as dr
from dtpipe_sim.worker import SimWorker


def trace(policy_path, seed, sample, horizon):
    """One episode's rows (step, translation, gripper, eef position) and its success step."""
    policy = dr.Policy.load(policy_path)
    meta = policy.metadata
    source = next(iter(meta["env_args"]))
    sim = SimWorker()
    sim.op_make({"env_args": meta["env_args"][source]})
    obs = sim.op_reset({"seed": seed})["obs"]
    keys = [name for name, _ in policy.obs_keys]
    episode = policy.episode(target="p95", seed=0, sample=sample)
    rows = []
    for t in range(1, horizon + 1):
        action = episode.act(np.concatenate([obs[k] for k in keys]))
        step = sim.op_step({"action": action.tolist()})
        obs = step["obs"]
        rows.append((t, action[:3], float(action[-1]), obs["robot0_eef_pos"]))
        if step["success"]:
            return rows, t
        episode.observe_reward(0.0)
    return rows, None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy")
    parser.add_argument("--mode", action="store_true", help="the mode instead of a sample")
    # Evaluation starts are at or above 2^31 (collection seeds are below).
    parser.add_argument("--seed", type=int, default=2**31)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=200)
    args = parser.parse_args()
    rows, success = trace(args.policy, args.seed, not args.mode, args.horizon)
    print(f"seed {args.seed}, actions {'mode' if args.mode else 'sampled'}: "
          + (f"success at step {success}" if success else f"no success in {len(rows)} steps"))
    print(f"{'step':>5}  {'dx':>6} {'dy':>6} {'dz':>6}  {'grip':>5}  {'eef x':>6} {'eef y':>6} {'eef z':>6}")
    shown = rows[args.every - 1 :: args.every]
    if not shown or shown[-1] is not rows[-1]:
        shown.append(rows[-1])
    for t, move, grip, eef in shown:
        print(f"{t:>5}  {move[0]:>6.2f} {move[1]:>6.2f} {move[2]:>6.2f}  {grip:>5.2f}  "
              f"{eef[0]:>6.3f} {eef[1]:>6.3f} {eef[2]:>6.3f}")


if __name__ == "__main__":
    main()
