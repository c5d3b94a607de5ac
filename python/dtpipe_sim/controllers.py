"""Scripted staged-waypoint controllers for Lift and PickPlaceCan, parameterised by skill.

They read only observations (robomimic key names): `robot0_eef_pos`, `robot0_eef_quat`,
and the object position inside `object`. Where it sits in `object` differs by task (Lift's
`cube_pos` comes first, Can's `Can_pos` after the can-to-eef entries), so it is looked up
in the `object_layout` of the worker's `info` op; Can also takes the target bin centre
from `info`. Actions are OSC_POSE
deltas in [-1, 1]: 3 position (1.0 = 5 cm), 3 axis-angle rotation (1.0 = 0.5 rad), 1
gripper (-1 open, +1 close).

Each task is one plain class holding a stage machine, so the Rust side can port it line by
line. Randomness (noise, hesitations, regrasps, target errors) comes from the numpy
Generator passed to `reset`, so an episode is reproducible from its seed.

Run `python -m dtpipe_sim.controllers --help` to measure success rates through a worker.
"""

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

POS_SCALE = 0.05  # metres commanded by a position action of 1.0 (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians commanded by a rotation action of 1.0
GRIP_OPEN = -1.0
GRIP_CLOSE = 1.0


@dataclass(frozen=True)
class Skill:
    """How well an operator (or machine policy) executes the same waypoint plan."""

    gain: float = 1.0  # fraction of the position error commanded each step
    max_speed: float = 1.0  # cap on the position action's largest component
    noise_std: float = 0.0  # Gaussian noise added to every action dimension
    hesitation_prob: float = 0.0  # per-step chance of starting a pause (zero motion)
    hesitation_steps: int = 6  # longest pause, in steps (drawn uniformly from 1..this)
    regrasp_prob: float = 0.0  # chance, once lifting starts, to let go and grasp again
    target_error: float = 0.0  # std (m) of a per-attempt xy error in where the object is thought to be
    close_steps: int = 6  # steps spent closing the gripper before lifting


# Named skills. ph: one proficient operator. mh: better/okay/worse operators (two each in a
# collection, see operator_skill). mg-1..mg-4: machine policies of graded competence, run for
# 150 steps, meant to be used in equal shares; they differ per task because Can's plan is
# three times longer than Lift's (a proficient Can episode already needs ~120 steps).
PRESETS = {
    "ph": Skill(gain=1.0, noise_std=0.02),
    "mh-better": Skill(gain=0.8, noise_std=0.05, hesitation_prob=0.02, regrasp_prob=0.05),
    "mh-okay": Skill(gain=0.6, noise_std=0.1, hesitation_prob=0.04, regrasp_prob=0.15,
                     target_error=0.004),
    "mh-worse": Skill(gain=0.45, max_speed=0.8, noise_std=0.2, hesitation_prob=0.06,
                      hesitation_steps=10, regrasp_prob=0.3, target_error=0.008),
}
MG_PRESETS = {
    "lift": {
        "mg-1": Skill(gain=0.6, noise_std=0.5, target_error=0.018),
        "mg-2": Skill(gain=0.55, noise_std=0.6, target_error=0.021),
        "mg-3": Skill(gain=0.5, noise_std=0.7, target_error=0.025),
        "mg-4": Skill(gain=0.4, noise_std=1.0, target_error=0.035),
    },
    "can": {
        "mg-1": Skill(gain=1.0, noise_std=0.25, target_error=0.01),
        "mg-2": Skill(gain=1.0, noise_std=0.35, target_error=0.012),
        "mg-3": Skill(gain=0.9, noise_std=0.45, target_error=0.018),
        "mg-4": Skill(gain=0.9, noise_std=0.55, target_error=0.022),
    },
}
MG_HORIZON = 150


def skill_for(task, name):
    """The named preset for `task` (ph, mh-better, mh-okay, mh-worse, mg-1..mg-4)."""
    if name in PRESETS:
        return PRESETS[name]
    if name in MG_PRESETS.get(task, {}):
        return MG_PRESETS[task][name]
    raise ValueError(f"no skill preset '{name}' for task '{task}'")


def preset_names(task):
    return list(PRESETS) + list(MG_PRESETS.get(task, {}))


def operator_skill(level, index):
    """Skill of mh operator `index` (0-based) at `level`: the preset, made a little slower
    or faster per operator so the two operators of a level differ."""
    base = PRESETS[f"mh-{level}"]
    factor = 1.0 + 0.1 * (index - 0.5)
    return replace(base, gain=base.gain * factor)


# ----- small geometry helpers (quaternions are xyzw, as robosuite reports them) ----------


def quat_conj(q):
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def rotation_error(q_target, q_current):
    """Axis-angle vector (world frame) rotating q_current onto q_target."""
    q = quat_mul(q_target, quat_conj(q_current))
    if q[3] < 0:  # shortest way round
        q = -q
    s = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2)
    if s < 1e-9:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, q[3])
    return q[:3] / s * angle


# ----- the shared waypoint machinery -------------------------------------------------------


class _Staged:
    """Turns a target (eef position, gripper command) into a skill-shaped action."""

    rot_gain = 0.5  # fraction of the orientation error commanded each step

    def __init__(self, skill):
        self.skill = skill
        self.rng = np.random.default_rng(0)
        self.hold_quat = None
        self.pause_left = 0

    def _begin(self, obs, rng):
        self.rng = rng
        self.hold_quat = np.array(obs["robot0_eef_quat"])  # keep the start orientation (down)
        self.pause_left = 0
        self.stage_steps = 0

    def _offset(self):
        e = self.skill.target_error
        if e <= 0:
            return np.zeros(3)
        return np.array([self.rng.normal(0, e), self.rng.normal(0, e), 0.0])

    def _action(self, obs, target, grip):
        s = self.skill
        eef = np.array(obs["robot0_eef_pos"])
        pos = s.gain * (target - eef) / POS_SCALE
        biggest = np.max(np.abs(pos))
        if biggest > s.max_speed:
            pos *= s.max_speed / biggest
        rot = self.rot_gain * rotation_error(self.hold_quat, np.array(obs["robot0_eef_quat"])) / ROT_SCALE
        action = np.concatenate([pos, rot, [grip]])
        # A hesitating operator stops moving but keeps the gripper as it was.
        if self.pause_left > 0:
            self.pause_left -= 1
            action[:6] = 0.0
        elif s.hesitation_prob > 0 and self.rng.random() < s.hesitation_prob:
            self.pause_left = int(self.rng.integers(1, s.hesitation_steps + 1)) - 1
            action[:6] = 0.0
        if s.noise_std > 0:
            action = action + self.rng.normal(0.0, s.noise_std, size=7)
        return np.clip(action, -1.0, 1.0)

    def _object_pos(self, obs):
        return np.array(obs["object"][self.obj])

    def _goto(self, stage):
        self.stage = stage
        self.stage_steps = 0


def object_pos_slice(info, name):
    """Slice of `object` holding observable `name`, from the worker's info.object_layout."""
    for entry in info["object_layout"]:
        if entry["name"] == name:
            return slice(entry["offset"], entry["offset"] + entry["dim"])
    raise ValueError(f"'{name}' is not in the env's object observations")


class LiftController(_Staged):
    """Lift: above the cube -> descend -> close -> lift.

    Stages:
      approach  eef to 8 cm above the (believed) cube position, gripper open;
                next when within 1 cm in xy and 2 cm in z.
      descend   eef to the cube centre less 5 mm; next within 1 cm, or after 40 steps.
      close     hold position, gripper closing, for skill.close_steps steps.
      lift      eef to 12 cm above the grasp point, gripper closed. If the cube is not
                in the hand (more than 4 cm below the eef once 5 cm up), or on a
                deliberate regrasp, open and go back to approach with a new target error.
    """

    APPROACH_HEIGHT = 0.08
    GRASP_DEPTH = -0.005
    LIFT_HEIGHT = 0.12

    def reset(self, obs, info, rng):
        self.obj = object_pos_slice(info, "cube_pos")
        self._begin(obs, rng)
        self._new_attempt()

    def _new_attempt(self):
        self.offset = self._offset()
        self.will_regrasp = self.rng.random() < self.skill.regrasp_prob
        self.grasp_pos = None
        self._goto("approach")

    def act(self, obs):
        self.stage_steps += 1
        eef = np.array(obs["robot0_eef_pos"])
        cube = self._object_pos(obs) + self.offset
        if self.stage == "approach":
            target = cube + [0, 0, self.APPROACH_HEIGHT]
            err = target - eef
            if np.linalg.norm(err[:2]) < 0.01 and abs(err[2]) < 0.02:
                self._goto("descend")
            return self._action(obs, target, GRIP_OPEN)
        if self.stage == "descend":
            target = cube + [0, 0, self.GRASP_DEPTH]
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 40:
                self.grasp_pos = eef.copy()
                self._goto("close")
            return self._action(obs, target, GRIP_OPEN)
        if self.stage == "close":
            if self.stage_steps >= self.skill.close_steps:
                self._goto("lift")
            return self._action(obs, self.grasp_pos, GRIP_CLOSE)
        # lift
        target = self.grasp_pos + [0, 0, self.LIFT_HEIGHT]
        risen = eef[2] - self.grasp_pos[2]
        dropped = eef[2] - self._object_pos(obs)[2] > 0.04
        if risen > 0.05 and (dropped or self.will_regrasp):
            self._new_attempt()
            self.will_regrasp = False  # a deliberate regrasp happens once per episode
            return self._action(obs, eef + [0, 0, 0.02], GRIP_OPEN)
        return self._action(obs, target, GRIP_CLOSE)


class CanController(_Staged):
    """PickPlaceCan: above the can -> descend -> close -> lift -> carry over the target
    bin -> lower -> release -> retreat (success needs the eef over ~4 cm from the can).

    Stages:
      approach  eef 10 cm above the can, open; next within 1 cm xy, 2 cm z.
      descend   eef to the can centre; next within 1 cm, or after 40 steps.
      close     hold, closing, for skill.close_steps steps.
      lift      eef up to CARRY_Z, closed; next within 3 cm in z. Back to approach
                (open) if the can is not in the hand or on a deliberate regrasp.
      carry     eef to CARRY_Z over the target bin centre; next within 2 cm xy.
                Back to approach if the can falls out on the way.
      lower     eef down to 15 cm above the bin centre (the can drops the last few cm);
                next within 3 cm in xy and in z, or after 30 steps.
      release   open for 5 steps.
      retreat   eef up to CARRY_Z over the bin, open; stays there.
    """

    APPROACH_HEIGHT = 0.10
    CARRY_Z = 1.05
    RELEASE_HEIGHT = 0.15
    RELEASE_STEPS = 5

    def reset(self, obs, info, rng):
        if "target_bin_pos" not in info:
            raise ValueError("CanController needs 'target_bin_pos' from the worker's info op")
        self.bin = np.array(info["target_bin_pos"], dtype=float)
        self.obj = object_pos_slice(info, "Can_pos")
        self._begin(obs, rng)
        self._new_attempt()

    def _new_attempt(self):
        self.offset = self._offset()
        self.will_regrasp = self.rng.random() < self.skill.regrasp_prob
        self.grasp_pos = None
        self._goto("approach")

    def _holding(self, obs):
        return np.linalg.norm(np.array(obs["robot0_eef_pos"]) - self._object_pos(obs)) < 0.05

    def act(self, obs):
        self.stage_steps += 1
        eef = np.array(obs["robot0_eef_pos"])
        can = self._object_pos(obs) + self.offset
        if self.stage == "approach":
            target = can + [0, 0, self.APPROACH_HEIGHT]
            err = target - eef
            if np.linalg.norm(err[:2]) < 0.01 and abs(err[2]) < 0.02:
                self._goto("descend")
            return self._action(obs, target, GRIP_OPEN)
        if self.stage == "descend":
            target = can
            if np.linalg.norm(target - eef) < 0.01 or self.stage_steps > 40:
                self.grasp_pos = eef.copy()
                self._goto("close")
            return self._action(obs, target, GRIP_OPEN)
        if self.stage == "close":
            if self.stage_steps >= self.skill.close_steps:
                self._goto("lift")
            return self._action(obs, self.grasp_pos, GRIP_CLOSE)
        if self.stage == "lift":
            target = np.array([self.grasp_pos[0], self.grasp_pos[1], self.CARRY_Z])
            risen = eef[2] - self.grasp_pos[2]
            if risen > 0.05 and (not self._holding(obs) or self.will_regrasp):
                self._new_attempt()
                self.will_regrasp = False
                return self._action(obs, eef + [0, 0, 0.02], GRIP_OPEN)
            if abs(target[2] - eef[2]) < 0.03:
                self._goto("carry")
            return self._action(obs, target, GRIP_CLOSE)
        if self.stage == "carry":
            target = np.array([self.bin[0], self.bin[1], self.CARRY_Z])
            if not self._holding(obs):
                self._new_attempt()
                return self._action(obs, eef, GRIP_OPEN)
            if np.linalg.norm(target[:2] - eef[:2]) < 0.02:
                self._goto("lower")
            return self._action(obs, target, GRIP_CLOSE)
        if self.stage == "lower":
            target = self.bin + [0, 0, self.RELEASE_HEIGHT]
            err = target - eef
            if (np.linalg.norm(err[:2]) < 0.03 and abs(err[2]) < 0.03) or self.stage_steps > 30:
                self._goto("release")
            return self._action(obs, target, GRIP_CLOSE)
        if self.stage == "release":
            if self.stage_steps >= self.RELEASE_STEPS:
                self._goto("retreat")
            return self._action(obs, eef, GRIP_OPEN)
        # retreat
        target = np.array([self.bin[0], self.bin[1], self.CARRY_Z])
        return self._action(obs, target, GRIP_OPEN)


CONTROLLERS = {"lift": LiftController, "can": CanController}


def make_controller(task, skill):
    if task not in CONTROLLERS:
        raise ValueError(f"no scripted controller for task '{task}'; expected one of {sorted(CONTROLLERS)}")
    return CONTROLLERS[task](skill)


# ----- running episodes through a worker ---------------------------------------------------


def run_episode(client, task, skill, seed, horizon):
    """One episode on a worker that has already made `task`. Stops at the first success.

    Returns (success, steps taken)."""
    reset = client.call("reset", seed=seed)
    info = client.call("info")
    controller = make_controller(task, skill)
    # Controller randomness is kept apart from the env's, both derived from the seed.
    controller.reset(reset["obs"], info, np.random.default_rng([seed, 1]))
    obs = reset["obs"]
    for t in range(horizon):
        step = client.call("step", action=controller.act(obs).tolist())
        obs = step["obs"]
        if step["success"]:
            return True, t + 1
    return False, horizon


def measure(client, task, skill, episodes, horizon, seed):
    client.call("make", task=task)
    results = [run_episode(client, task, skill, seed + i, horizon) for i in range(episodes)]
    wins = [steps for ok, steps in results if ok]
    return {
        "success_rate": len(wins) / episodes,
        "mean_steps_to_success": float(np.mean(wins)) if wins else None,
    }


def main(argv=None):
    from dtpipe_sim.client import WorkerClient

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=sorted(CONTROLLERS), action="append",
                        help="task to measure (repeatable; default both)")
    parser.add_argument("--skill", action="append",
                        help="preset name (repeatable; default all): ph, mh-better, mh-okay, "
                             "mh-worse, mg-1..mg-4")
    parser.add_argument("--noise", type=float, action="append", default=[],
                        help="also measure the ph skill with this Gaussian action noise std (repeatable)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--horizon", type=int, help="episode horizon for every setting "
                        f"(default 200 Lift, 400 Can; {MG_HORIZON} for mg presets)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    args = parser.parse_args(argv)

    tasks = args.task or ["lift", "can"]
    default_horizon = {"lift": 200, "can": 400}

    def settings(task):
        for name in args.skill or preset_names(task):
            horizon = MG_HORIZON if name.startswith("mg") else default_horizon[task]
            yield name, skill_for(task, name), args.horizon or horizon
        for n in args.noise:
            yield f"ph, noise {n}", replace(PRESETS["ph"], noise_std=n), args.horizon or default_horizon[task]

    print("| task | skill | horizon | episodes | success | mean steps to success |")
    print("|---|---|---|---|---|---|")
    with WorkerClient() as client:
        for task in tasks:
            for name, skill, horizon in settings(task):
                start = time.time()
                r = measure(client, task, skill, args.episodes, horizon, args.seed)
                mean = "-" if r["mean_steps_to_success"] is None else f"{r['mean_steps_to_success']:.0f}"
                print(f"| {task} | {name} | {horizon} | {args.episodes} | "
                      f"{100 * r['success_rate']:.0f}% | {mean} |", flush=True)
                print(f"  ({time.time() - start:.0f} s; {asdict(skill)})", file=sys.stderr)

if __name__ == "__main__":
    main()
