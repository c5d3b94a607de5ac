"""Steps one robosuite env in a single Python process, the way a `dtpipe_sim` worker does
(same env construction, same per-step obs dict), without the framed protocol or a policy.

It is the reference `scripts/bench_eval.sh` compares `dtpipe eval`'s env steps/s with: the same
number of steps, with a reset every `--horizon` steps, random actions in [-1, 1].

    python python/bench/env_steps.py --task lift --steps 1600 --horizon 100 --json
"""

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="lift", choices=["lift", "can"])
    parser.add_argument("--steps", type=int, default=1600)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--seed", type=int, default=2**31)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from dtpipe_sim.worker import SimWorker, pin_blas_kernels

    pin_blas_kernels()  # the worker's BLAS kernels, set before numpy loads
    import numpy as np

    worker = SimWorker()
    worker.op_make({"task": args.task})
    rng = np.random.default_rng(0)
    # The first reset and step pay one-time costs (numba, caches); time what follows.
    worker.op_reset({"seed": args.seed})
    worker.op_step({"action": [0.0] * 7})

    start = time.perf_counter()
    reset_s = 0.0
    for t in range(args.steps):
        if t % args.horizon == 0:
            r0 = time.perf_counter()
            worker.op_reset({"seed": args.seed + 1 + t // args.horizon})
            reset_s += time.perf_counter() - r0
        worker.op_step({"action": rng.uniform(-1.0, 1.0, 7).tolist()})
    wall = time.perf_counter() - start
    result = {
        "task": args.task,
        "steps": args.steps,
        "horizon": args.horizon,
        "wall_s": wall,
        "steps_per_s": args.steps / wall,
        "reset_share": reset_s / wall,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{args.task}: {args.steps} steps in {wall:.2f} s = {result['steps_per_s']:.0f} "
            f"steps/s ({100 * result['reset_share']:.0f}% of it in resets)"
        )


if __name__ == "__main__":
    main()
