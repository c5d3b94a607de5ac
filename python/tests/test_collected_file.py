"""A file written by `dtpipe collect`, as robomimic users would open it: h5py sees robomimic's
layout, and robosuite rebuilds the env from the stored env_args the way robomimic does and lands
in the recorded observations when set to the recorded states."""

import json
import os
import subprocess

import h5py
import numpy as np
import pytest

from dtpipe_cli import DTPIPE


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    path = tmp_path_factory.mktemp("collect") / "lift_ph.hdf5"
    subprocess.run(
        [DTPIPE, "collect", "--task", "lift", "--tier", "ph", "--episodes", "2", "--seed", "11", "--output", str(path)],
        check=True,
        env={**os.environ, "DTPIPE_LOG": "warn", "MUJOCO_GL": "disable"},
    )
    return path


def test_layout_is_robomimics(collected):
    with h5py.File(collected, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_kwargs"].get("seed") is None, "episode seeds stay out of env_args"
        demos = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        assert demos == ["demo_0", "demo_1"]
        assert int(data.attrs["total"]) == sum(int(data[d].attrs["num_samples"]) for d in demos)
        for name in demos:
            demo = data[name]
            n = int(demo.attrs["num_samples"])
            assert isinstance(demo.attrs["model_file"], str) and demo.attrs["model_file"].startswith("<mujoco")
            assert demo["actions"].shape == (n, 7) and demo["actions"].dtype == np.float64
            assert np.abs(demo["actions"][:]).max() <= 1.0
            assert demo["rewards"].shape == (n,) and demo["dones"].shape == (n,)
            rewards, dones = demo["rewards"][:], demo["dones"][:]
            assert rewards.max() == 1.0, "ph demos succeed"
            # done_mode 2: done at success steps and at the last step.
            assert np.array_equal(dones.astype(bool), (rewards >= 1) | (np.arange(n) == n - 1))
            assert demo["states"].shape == (n, 32)
            keys = set(demo["obs"].keys())
            assert {"object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"} <= keys
            assert "robot0_proprio-state" not in keys and "object-state" not in keys
            assert keys == set(demo["next_obs"].keys())
            for key in keys:
                assert np.allclose(demo["next_obs"][key][:-1], demo["obs"][key][1:]), key
        masks = {k: {x.decode() for x in f["mask"][k][:]} for k in f["mask"]}
        assert masks["train"] | masks["valid"] == set(demos) and not masks["train"] & masks["valid"]


def test_robosuite_rebuilds_the_env_from_env_args(collected):
    import robosuite

    with h5py.File(collected, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        demo = f["data/demo_1"]
        xml = demo.attrs["model_file"]
        states = demo["states"][:]
        eef = demo["obs/robot0_eef_pos"][:]
        cube = demo["obs/object"][:]
    # What robomimic's EnvRobosuite does with a stored env_args.
    kwargs = dict(env_args["env_kwargs"])
    kwargs.update(has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
    env = robosuite.make(env_args["env_name"], **kwargs)
    try:
        for t in [0, len(states) // 2, len(states) - 1]:
            env.reset()
            env.reset_from_xml_string(xml)
            env.sim.reset()
            env.sim.set_state_from_flattened(states[t])
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            assert np.allclose(obs["robot0_eef_pos"], eef[t], atol=1e-6), t
            assert np.allclose(obs["object-state"], cube[t], atol=1e-6), t
    finally:
        env.close()
