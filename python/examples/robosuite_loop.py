"""A robosuite loop driven by the dtpipe_runtime wheel, no PyTorch:

    .venv/bin/python python/examples/robosuite_loop.py policy.onnx [SEED]

The env is robosuite built from the policy's recorded env_args with robomimic's settings and
observations (dtpipe_sim's SimWorker, in this process: the env `dtpipe eval` steps). The
return-to-go is lowered by the reward the training data used: the seed's semi-sparse bonus
max(H - t, 0) at the first success step t (dtpipe's default reward spec)."""

import sys

import numpy as np

import dtpipe_runtime as dr
from dtpipe_sim.worker import SimWorker


def run(policy_path, seed=0, horizon=200):
    """One episode; returns (success step or None, steps taken)."""
    policy = dr.Policy.load(policy_path)
    meta = policy.metadata
    assert meta["reward"]["kind"] == "semi-sparse", "this example shapes the semi-sparse reward"
    source = next(iter(meta["env_args"]))  # the first data source's env
    sim = SimWorker()
    sim.op_make({"env_args": meta["env_args"][source]})
    obs = sim.op_reset({"seed": seed})["obs"]
    keys = [name for name, _ in policy.obs_keys]  # the order the policy concatenates them
    episode = policy.episode(target="p95", seed=seed)
    for t in range(1, horizon + 1):
        action = episode.act(np.concatenate([obs[k] for k in keys]))
        step = sim.op_step({"action": action.tolist()})
        obs = step["obs"]
        if step["success"]:
            episode.observe_reward(max(meta["reward"]["bonus_horizon"] - t, 0))
            return t, episode.steps
        episode.observe_reward(0.0)
    return None, episode.steps


if __name__ == "__main__":
    success, steps = run(sys.argv[1], seed=int(sys.argv[2]) if len(sys.argv) > 2 else 0)
    print(f"success at step {success}" if success else f"no success in {steps} steps")
