"""Build a Lift env and step it once, so robosuite's numba functions are compiled and cached.

Without a warm cache the first step after import spends seconds in numba compilation.
"""

import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")


def main() -> None:
    import numpy as np
    import robosuite

    start = time.time()
    env = robosuite.make(
        "Lift",
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=True,
        reward_shaping=False,
        control_freq=20,
        ignore_done=True,
    )
    env.reset()
    env.step(np.zeros(env.action_dim))
    env.close()
    print(f"[setup] robosuite {robosuite.__version__} warm in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()
