"""Scripted controllers: geometry helpers offline, then real episodes through a worker."""

import math

import numpy as np
import pytest

from dtpipe_sim.controllers import (
    MG_PRESETS,
    PRESETS,
    LiftController,
    Skill,
    operator_skill,
    rotation_error,
    run_episode,
    skill_for,
)


def axis_angle_quat(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def test_rotation_error_recovers_axis_angle():
    down = axis_angle_quat([1, 0, 0], math.pi)  # eef pointing down
    turn = axis_angle_quat([0, 0, 1], 0.3)
    # target = turn * down, so the world-frame error from down to target is the turn itself.
    from dtpipe_sim.controllers import quat_mul

    target = quat_mul(turn, down)
    assert rotation_error(target, down) == pytest.approx([0, 0, 0.3], abs=1e-9)
    assert rotation_error(down, down) == pytest.approx([0, 0, 0])
    # q and -q are the same rotation: no spurious full turn.
    assert rotation_error(-target, down) == pytest.approx([0, 0, 0.3], abs=1e-9)


def fake_lift_obs(eef, cube):
    return {
        "robot0_eef_pos": list(eef),
        "robot0_eef_quat": list(axis_angle_quat([1, 0, 0], math.pi)),
        "robot0_gripper_qpos": [0.04, -0.04],
        "object": list(cube) + [0, 0, 0, 1] + [0, 0, 0],
    }


LIFT_INFO = {"object_layout": [{"name": "cube_pos", "offset": 0, "dim": 3},
                               {"name": "cube_quat", "offset": 3, "dim": 4},
                               {"name": "gripper_to_cube_pos", "offset": 7, "dim": 3}]}


def test_actions_stay_in_range_and_stages_advance():
    noisy = LiftController(Skill(noise_std=3.0, hesitation_prob=0.5))
    obs = fake_lift_obs([0.3, 0.3, 1.2], [0.0, 0.0, 0.82])
    noisy.reset(obs, LIFT_INFO, np.random.default_rng(0))
    actions = np.array([noisy.act(obs) for _ in range(200)])
    assert actions.min() >= -1.0 and actions.max() <= 1.0
    assert actions.std() > 0.3  # the noise is really there

    clean = LiftController(Skill())
    at_cube = fake_lift_obs([0.0, 0.0, 0.815], [0.0, 0.0, 0.82])
    clean.reset(at_cube, LIFT_INFO, np.random.default_rng(0))
    above = fake_lift_obs([0.0, 0.0, 0.90], [0.0, 0.0, 0.82])
    assert clean.act(above)[6] == -1.0 and clean.stage == "descend"
    clean.act(at_cube)
    assert clean.stage == "close"
    assert clean.act(at_cube)[6] == 1.0


def test_presets_cover_the_tiers():
    assert {"ph", "mh-better", "mh-okay", "mh-worse"} <= set(PRESETS)
    for task in ("lift", "can"):
        assert skill_for(task, "mg-1") == MG_PRESETS[task]["mg-1"]
    with pytest.raises(ValueError):
        skill_for("lift", "mg-9")
    assert operator_skill("okay", 0) != operator_skill("okay", 1)


@pytest.mark.parametrize("seed", [100, 101])
def test_ph_lifts_within_200_steps(lift_worker, seed):
    success, steps = run_episode(lift_worker, "lift", PRESETS["ph"], seed, 200)
    assert success, f"ph controller failed Lift with seed {seed}"
    assert steps < 200


def test_ph_places_the_can_within_400_steps(can_worker):
    success, steps = run_episode(can_worker, "can", PRESETS["ph"], 200, 400)
    assert success and steps < 400


def test_episodes_are_reproducible(lift_worker):
    skill = PRESETS["mh-worse"]
    assert run_episode(lift_worker, "lift", skill, 7, 60) == run_episode(lift_worker, "lift", skill, 7, 60)
