"""A robosuite env worker driven over stdin/stdout (`python -m dtpipe_sim.worker`).

Every message in both directions is a frame: a 4-byte little-endian unsigned length, then
that many bytes of payload: UTF-8 JSON holding one object, which in a response may be followed
by a NUL byte and the response's float arrays as little-endian float64 (so they cross the pipe
bit for bit without being printed and parsed as text). A client declares the protocol it speaks
in its first `ping`. The protocol is specified in schemas/env-protocol.md; this module is its
reference implementation.

stdout carries frames only. robosuite and MuJoCo print and log freely, so the frame
stream gets a private duplicate of fd 1 and fd 1 itself (and sys.stdout) is pointed at
stderr before robosuite is imported.

For measurements only: with `DTPIPE_SIM_TRACE=DIR` set, the worker records every request it
serves successfully (the op, the seconds its handler took, a reset's seed, a step's action) and
writes them to `DIR/trace-<pid>.json` when it stops, so a benchmark can replay an evaluation's
exact episodes and tell the simulator's time from the bridge's (python/bench/step_breakdown.py).
"""

import json
import os
import struct
import sys
import time
import traceback
from copy import deepcopy

PROTOCOL_VERSION = 2
# Ops a client may send before declaring its protocol: `ping` declares it, and `close` lets any
# client shut the worker down.
UNDECLARED_OPS = ("ping", "close")

# What a `step` and a `reset` can reply, in reply order; a request's `reply` picks a subset
# (evaluation needs no state, collection needs all).
STEP_FIELDS = ("obs", "reward", "success", "done", "state", "gripper_action")
RESET_FIELDS = ("obs", "state", "model_xml")
MAX_FRAME_BYTES = 64 * 1024 * 1024

# Short task names used on dtpipe's command line -> robosuite env names.
TASKS = {"lift": "Lift", "can": "PickPlaceCan"}

# Set by robomimic's EnvRobosuite on every env it builds (low-dim, no rendering), so they
# are part of the stored env_kwargs and are forced the same way when building from them.
ROBOMIMIC_FORCED_KWARGS = {
    "has_renderer": False,
    "has_offscreen_renderer": False,
    "ignore_done": True,
    "use_object_obs": True,
    "use_camera_obs": False,
    "camera_depths": False,
}

ROBOSUITE_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE


# The OpenBLAS kernel family every worker uses on x86-64 machines with AVX2 and FMA (see
# pin_blas_kernels).
PINNED_OPENBLAS_CORETYPE = "Haswell"


def pinned_blas_environment(environ, machine, cpu_flags):
    """The environment variables to add so that numpy's OpenBLAS picks the same kernels on
    every x86-64 machine with AVX2 and FMA.

    OpenBLAS chooses its kernels by CPU at load time (on an AVX-512 Xeon or EPYC "SkylakeX" or
    "Cooperlake", on an AVX2 EPYC "Zen", which runs the Haswell kernels). robosuite's
    controllers multiply and invert small matrices through it every step, and the kernels sum
    in different orders: the same episode's states differ from its first step by ULPs that
    contacts amplify (the same 1500-demo Lift MG collection had 368 successes on an AVX-512
    EPYC and 369, the count other machines gave, on that EPYC with this pin). A value the user set
    is kept; machines without AVX2 and FMA (which cannot run those kernels) and other
    architectures get nothing.
    """
    if "OPENBLAS_CORETYPE" in environ or machine not in ("x86_64", "AMD64"):
        return {}
    if not {"avx2", "fma"} <= set(cpu_flags):
        return {}
    return {"OPENBLAS_CORETYPE": PINNED_OPENBLAS_CORETYPE}


def cpu_flags():
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return line.split(":", 1)[1].split()
    except OSError:
        pass
    return []


def pin_blas_kernels():
    """Sets OPENBLAS_CORETYPE (pinned_blas_environment) before anything loads numpy."""
    import platform

    if "numpy" in sys.modules:
        print("dtpipe_sim.worker: numpy was loaded before the BLAS kernels could be pinned",
              file=sys.stderr)
        return
    os.environ.update(pinned_blas_environment(os.environ, platform.machine(), cpu_flags()))


class RequestError(Exception):
    """A request that cannot be served; answered with ok:false and the worker keeps serving."""


class FrameStream:
    """Length-prefixed JSON frames over a pair of binary streams."""

    def __init__(self, reader, writer):
        self.reader = reader
        self.writer = writer

    def _read_exact(self, n):
        chunks = []
        remaining = n
        while remaining > 0:
            chunk = self.reader.read(remaining)
            if not chunk:
                break
            chunks.append(chunk)
            remaining -= len(chunk)
        return b"".join(chunks)

    def read_frame(self):
        """Returns the payload bytes, or None on a clean EOF between frames."""
        header = self._read_exact(4)
        if not header:
            return None
        if len(header) < 4:
            raise EOFError("stdin closed inside a frame header")
        (length,) = struct.unpack("<I", header)
        if length > MAX_FRAME_BYTES:
            # The stream cannot be re-synchronised after a bogus length.
            raise OverflowError(f"frame of {length} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
        payload = self._read_exact(length)
        if len(payload) < length:
            raise EOFError(f"stdin closed inside a frame ({len(payload)} of {length} bytes)")
        return payload

    def write_frame(self, payload):
        self.writer.write(struct.pack("<I", len(payload)) + payload)
        self.writer.flush()


def encode_response(response):
    """A response object -> its payload bytes.

    Every numpy array among the response's values (and among its `obs` object's values) goes
    into the binary section, in order, named in the JSON's `f64` list (`state`,
    `obs/<key>`, ...); everything else stays JSON. Raises ValueError for NaN or infinity,
    in the JSON or in the arrays (a blown-up simulation), which JSON could not carry either.
    """
    head, arrays = {}, []
    for key, value in response.items():
        if key == "obs" and isinstance(value, dict):
            arrays.extend((f"obs/{k}", v) for k, v in value.items())
        elif _is_array(value):
            arrays.append((key, value))
        else:
            head[key] = value
    if not arrays:
        return json.dumps(head, allow_nan=False, separators=(",", ":")).encode("utf-8")
    import numpy as np

    values = np.concatenate([np.ravel(np.asarray(a, dtype=np.float64)) for _, a in arrays])
    if not np.all(np.isfinite(values)):
        bad = [name for name, a in arrays if not np.all(np.isfinite(a))]
        raise ValueError(f"non-finite values in {', '.join(bad)}")
    head["f64"] = [[name, int(np.size(a))] for name, a in arrays]
    text = json.dumps(head, allow_nan=False, separators=(",", ":")).encode("utf-8")
    # Valid JSON text never holds a NUL byte, so the first NUL ends it.
    return text + b"\0" + values.astype("<f8", copy=False).tobytes()


def _is_array(value):
    # numpy is imported by robosuite before any op returns an array; checking the module table
    # keeps this file importable (and the BLAS pin effective) without it.
    np = sys.modules.get("numpy")
    return np is not None and isinstance(value, np.ndarray)


def _reply_fields(req, allowed, op):
    """The fields a request asks its reply to carry (`reply`; all of `allowed` by default)."""
    fields = req.get("reply")
    if fields is None:
        return set(allowed)
    if not isinstance(fields, list) or not all(isinstance(f, str) for f in fields):
        raise RequestError("'reply' must be a list of field names")
    unknown = [f for f in fields if f not in allowed]
    if unknown:
        raise RequestError(
            f"'reply' names {', '.join(map(repr, unknown))}, which '{op}' does not reply; "
            f"it can reply {', '.join(allowed)}"
        )
    return set(fields)


def _floats(values):
    return [float(v) for v in values]


def _float_list(value, name, length=None):
    if not isinstance(value, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    ):
        raise RequestError(f"'{name}' must be a list of numbers")
    if length is not None and len(value) != length:
        raise RequestError(f"'{name}' must have {length} values, got {len(value)}")
    import numpy as np

    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise RequestError(f"'{name}' contains non-finite values")
    return arr


class SimWorker:
    """Holds one robosuite env and serves the protocol's ops on it."""

    def __init__(self, trace=False):
        # The requests served, when tracing (see the module docstring).
        self.trace = [] if trace else None
        self.env = None
        self.env_args = None
        self.task = None
        self.closing = False
        # The protocol the client declared in its ping (None until it has).
        self.client_protocol = None

    # ----- env construction -------------------------------------------------------------

    @staticmethod
    def default_env_args(task):
        import robosuite
        from robosuite.controllers import load_part_controller_config
        from robosuite.controllers.composite.composite_controller_factory import (
            refactor_composite_controller_config,
        )

        if task not in TASKS:
            raise RequestError(f"unknown task '{task}'; expected one of {sorted(TASKS)}")
        # The classic 1.4-style OSC_POSE arm controller, in robosuite 1.5's composite form.
        controller = refactor_composite_controller_config(
            load_part_controller_config(default_controller="OSC_POSE"), "Panda", ["right"]
        )
        env_kwargs = {
            "has_renderer": False,
            "has_offscreen_renderer": False,
            "ignore_done": True,
            "use_object_obs": True,
            "use_camera_obs": False,
            "control_freq": 20,
            "controller_configs": controller,
            "robots": ["Panda"],
            "camera_depths": False,
            "reward_shaping": False,
        }
        return {
            "env_name": TASKS[task],
            "env_version": robosuite.__version__,
            "type": ROBOSUITE_ENV_TYPE,
            "env_kwargs": env_kwargs,
        }

    @staticmethod
    def _build(env_args):
        import robosuite
        from robosuite.controllers.composite.composite_controller_factory import (
            refactor_composite_controller_config,
        )

        if not isinstance(env_args, dict):
            raise RequestError("'env_args' must be an object")
        for key in ("env_name", "type", "env_kwargs"):
            if key not in env_args:
                raise RequestError(f"'env_args' lacks '{key}'")
        if env_args["type"] != ROBOSUITE_ENV_TYPE:
            raise RequestError(
                f"'env_args.type' is {env_args['type']!r}; only robosuite envs (type 1) are supported"
            )
        if not isinstance(env_args["env_kwargs"], dict):
            raise RequestError("'env_args.env_kwargs' must be an object")

        stored = deepcopy(env_args)
        # As robomimic's serialize(): the version of the robosuite that actually runs it.
        stored["env_version"] = robosuite.__version__
        stored["env_kwargs"].update(ROBOMIMIC_FORCED_KWARGS)
        kwargs = deepcopy(stored["env_kwargs"])
        robots = kwargs.get("robots")
        if robots is None:
            raise RequestError("'env_args.env_kwargs' lacks 'robots'")
        robot = robots if isinstance(robots, str) else robots[0]
        # Files written by robosuite <= 1.4 hold a bare arm config ({"type": "OSC_POSE", ...}).
        if isinstance(kwargs.get("controller_configs"), dict):
            kwargs["controller_configs"] = refactor_composite_controller_config(
                kwargs["controller_configs"], robot, ["right"]
            )
        env = robosuite.make(stored["env_name"], **kwargs)
        # robomimic activates these on every env; keeps obs keys identical to its datasets.
        for name in env.observation_names:
            if "joint_pos" in name or "eef_vel" in name:
                env.modify_observable(observable_name=name, attribute="active", modifier=True)
        return env, stored

    # ----- helpers ----------------------------------------------------------------------

    def _require_env(self):
        if self.env is None:
            raise RequestError("no env: send 'make' first")
        return self.env

    def _obs(self):
        """robomimic's low-dim obs dict: 'object' plus every robot0_* key but proprio-state,
        computed from the current sim state."""
        import numpy as np

        env = self.env
        # Two forced updates: in the first, observables derived from others (object-to-eef)
        # read the cache before their inputs are refreshed. The first needs no obs dict
        # (robosuite's _get_observations(force_update=True) is this update, then the dict).
        env._update_observables(force=True)
        raw = env._get_observations(force_update=True)
        # Copies: the values may be robosuite's cached arrays, which the next update rewrites.
        out = {"object": np.array(np.ravel(raw["object-state"]), dtype=np.float64)}
        for robot in env.robots:
            prefix = robot.robot_model.naming_prefix
            for key, value in raw.items():
                if key.startswith(prefix) and key not in out and not key.endswith("proprio-state"):
                    out[key] = np.array(np.ravel(value), dtype=np.float64)
        return out

    def _object_layout(self):
        """Where each named object observable sits inside 'object' (robosuite's
        object-state concatenates the active object-modality observables in this order)."""
        import numpy as np

        layout, offset = [], 0
        for name, observable in self.env._observables.items():
            if observable.modality == "object" and observable.is_enabled() and observable.is_active():
                dim = int(np.size(observable.obs))
                layout.append({"name": name, "offset": offset, "dim": dim})
                offset += dim
        return layout

    def _state(self):
        return self.env.sim.get_state().flatten()

    def _compile_model(self, xml):
        """Rebuild the sim from a model XML as robomimic's reset_to does (edit_model_xml
        re-points asset paths at this robosuite install)."""
        self.env.reset_from_xml_string(self.env.edit_model_xml(xml))
        self.env.sim.reset()

    def _gripper_action(self):
        import numpy as np

        robot = self.env.robots[0]
        return np.array(robot.gripper["right"].current_action, dtype=np.float64)

    def _seed(self, seed):
        import numpy as np

        # Everything robosuite 1.5 samples at reset (placement, init noise, cube size) draws
        # from env.rng, a Generator shared by reference with the samplers: re-seeding it in
        # place reaches all of them. numpy's global RNG is seeded too for anything else.
        fresh = np.random.default_rng(seed)
        self.env.rng.bit_generator.state = fresh.bit_generator.state
        np.random.seed(np.random.SeedSequence(seed).generate_state(4))

    def _resync_controllers(self, initial_qpos, gripper_action):
        """Re-sync the controller state that the flattened MuJoCo state does not hold.

        OSC's nullspace term pulls the arm toward the joint positions it had when the
        episode began (initial_qpos); without them the current ones stand in, which is exact
        only at the episode's first step. The gripper ramps its command (current_action)
        across steps, so it must be restored to replay the next step.
        """
        import numpy as np

        robot = self.env.robots[0]
        arm = robot.part_controllers["right"]
        arm.update(force=True)  # refresh the cached joint and eef state from the new sim state
        if initial_qpos is None:
            initial_qpos = np.array(self.env.sim.data.qpos[arm.qpos_index])
        # Nullspace target (resets the goal too), then force a fresh update on the next step.
        arm.update_initial_joints(initial_qpos)
        arm.reset_goal()
        arm.new_update = True
        grip = robot.part_controllers["right_gripper"]
        grip.update(force=True)
        grip.reset_goal()
        grip.new_update = True
        if gripper_action is not None:
            robot.gripper["right"].current_action = np.array(gripper_action, dtype=np.float64)

    # ----- ops --------------------------------------------------------------------------

    def op_ping(self, req):
        declared = req.get("protocol")
        if declared is not None:
            if declared != PROTOCOL_VERSION:
                raise RequestError(
                    f"the client speaks env protocol {declared!r}; this worker speaks "
                    f"{PROTOCOL_VERSION} (the venv's dtpipe_sim and the dtpipe binary come "
                    "from different versions: rerun scripts/setup.sh from the dtpipe checkout)"
                )
            self.client_protocol = declared
        return {"protocol": PROTOCOL_VERSION}

    def op_make(self, req):
        if "env_args" in req and "task" in req:
            raise RequestError("'make' takes either 'task' or 'env_args', not both")
        if "env_args" in req:
            env_args = req["env_args"]
            task = next((t for t, name in TASKS.items() if isinstance(env_args, dict)
                         and env_args.get("env_name") == name), None)
        elif "task" in req:
            task = req["task"]
            env_args = self.default_env_args(task)
        else:
            raise RequestError("'make' needs 'task' (lift|can) or 'env_args'")
        if self.env is not None:
            self.env.close()
            self.env = None
        env, stored = self._build(env_args)
        self.env, self.env_args, self.task = env, stored, task
        env.reset()
        obs = self._obs()
        return {
            "env_args": deepcopy(stored),
            "action_dim": int(env.action_dim),
            "obs_keys": {k: len(v) for k, v in obs.items()},
            "state_dim": int(self._state().shape[0]),
        }

    def op_reset(self, req):
        env = self._require_env()
        seed = req.get("seed")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0 or seed >= 2**64:
            raise RequestError("'reset' needs 'seed', an integer in [0, 2^64)")
        rebuild = req.get("rebuild", False)
        if not isinstance(rebuild, bool):
            raise RequestError("'rebuild' must be true or false")
        fields = _reply_fields(req, RESET_FIELDS, "reset")
        self._seed(seed)
        env.reset()
        # Printing the model (~45 KB) costs a few ms: only for a rebuild or a reply that asks.
        xml = env.sim.model.get_xml() if rebuild or "model_xml" in fields else None
        if rebuild:
            # The saved XML holds the compiled model's numbers rounded, so a sim compiled from
            # it (as every replay builds one) differs from this one in the last digits, enough
            # to move contact steps. Continue in that sim, from the same state, so that the
            # episode recorded is the one a replay of its model_file reproduces exactly.
            state = env.sim.get_state().flatten()
            self._compile_model(xml)
            env.sim.set_state_from_flattened(state)
            env.sim.forward()
            self._resync_controllers(None, None)
        parts = {"obs": self._obs, "state": self._state, "model_xml": lambda: xml}
        return {name: parts[name]() for name in RESET_FIELDS if name in fields}

    def op_reset_to(self, req):
        env = self._require_env()
        if "state" not in req:
            raise RequestError("'reset_to' needs 'state'")
        state = _float_list(req["state"], "state")
        initial_state = req.get("initial_state")
        if initial_state is not None:
            initial_state = _float_list(initial_state, "initial_state")
        gripper_action = req.get("gripper_action")
        if gripper_action is not None:
            gripper_action = _float_list(gripper_action, "gripper_action")
            # dof values as after a reset, or one per finger joint as 'step' reports it.
            gripper = env.robots[0].gripper["right"]
            allowed = {gripper.dof, len(gripper.init_qpos)}
            if gripper_action.shape[0] not in allowed:
                raise RequestError(
                    f"'gripper_action' must have {' or '.join(map(str, sorted(allowed)))} values, "
                    f"got {gripper_action.shape[0]}"
                )
        if "model_xml" in req:
            xml = req["model_xml"]
            if not isinstance(xml, str) or not xml:
                raise RequestError("'model_xml' must be a non-empty string")
            # robomimic's procedure: reset, then rebuild the sim from the stored model.
            env.reset()
            self._compile_model(xml)
        expected = env.sim.get_state().flatten().shape[0]
        if state.shape[0] != expected:
            raise RequestError(f"'state' has {state.shape[0]} values; this env's state has {expected}")
        if initial_state is not None and initial_state.shape[0] != expected:
            raise RequestError(
                f"'initial_state' has {initial_state.shape[0]} values; this env's state has {expected}"
            )
        env.sim.set_state_from_flattened(state)
        env.sim.forward()
        initial_qpos = None
        if initial_state is not None:
            # Flattened state layout: [time, qpos (nq), qvel (nv)].
            qpos = initial_state[1 : 1 + env.sim.model.nq]
            initial_qpos = qpos[env.robots[0].part_controllers["right"].qpos_index]
        self._resync_controllers(initial_qpos, gripper_action)
        return {"obs": self._obs()}

    def op_step(self, req):
        env = self._require_env()
        if "action" not in req:
            raise RequestError("'step' needs 'action'")
        action = _float_list(req["action"], "action", int(env.action_dim))
        fields = _reply_fields(req, STEP_FIELDS, "step")
        _raw, _reward, done, _info = env.step(action)
        # robosuite's step obs are sampled at a drifting physics substep (mm behind the final
        # state), and after mj_step the kinematics lag qpos by one substep. robomimic's
        # datasets hold obs computed from each stored state (as reset_to does), so do that.
        env.sim.forward()
        parts = {
            "obs": self._obs,
            "reward": lambda: float(env.reward()),  # of the final state, as robomimic's datasets
            "success": lambda: bool(env._check_success()),
            "done": lambda: bool(done),
            "state": self._state,
            "gripper_action": self._gripper_action,
        }
        return {name: parts[name]() for name in STEP_FIELDS if name in fields}

    def op_get_state(self, req):
        self._require_env()
        return {"state": self._state()}

    def op_model_xml(self, req):
        env = self._require_env()
        return {"model_xml": env.sim.model.get_xml()}

    def op_env_args(self, req):
        self._require_env()
        return {"env_args": deepcopy(self.env_args)}

    def op_info(self, req):
        env = self._require_env()
        robot = env.robots[0]
        info = {
            "env_name": self.env_args["env_name"],
            "task": self.task,
            "timestep": int(env.timestep),
            "control_freq": float(env.control_freq),
            "gripper_speed": float(robot.gripper["right"].speed),
            "gripper_action": _floats(self._gripper_action()),
            "object_layout": self._object_layout(),
            # The flattened state is [time, qpos (nq), qvel (nv)]; free joints (loose objects)
            # get their own replay tolerance on velocity, so say where they are.
            "nq": int(env.sim.model.nq),
            "nv": int(env.sim.model.nv),
            "free_joint_qvel": [
                [int(env.sim.model.jnt_dofadr[j]), int(env.sim.model.jnt_dofadr[j]) + 6]
                for j in range(env.sim.model.njnt)
                if int(env.sim.model.jnt_type[j]) == 0  # mjJNT_FREE
            ],
        }
        arena = getattr(env.model, "mujoco_arena", None)
        if hasattr(arena, "table_offset"):
            info["table_height"] = float(arena.table_offset[2])
        if self.env_args["env_name"].startswith("PickPlace"):
            can_id = env.object_to_id["can"]
            info["target_bin_pos"] = _floats(env.target_bin_placements[can_id])
        return info

    def op_close(self, req):
        self.closing = True
        return {}

    def op_crash(self, req):
        os._exit(3)

    def op_hang(self, req):
        while True:
            time.sleep(3600)

    def handle(self, payload):
        """One request payload -> one response object. Never raises for a bad request."""
        try:
            req = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            return {"ok": False, "error": f"request is not valid UTF-8 JSON: {exc}"}
        if not isinstance(req, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        op = req.get("op")
        if not isinstance(op, str):
            return {"ok": False, "error": "request lacks a string 'op'"}
        handler = getattr(self, f"op_{op}", None)
        if handler is None:
            return {"ok": False, "error": f"unknown op '{op}'"}
        if self.client_protocol is None and op not in UNDECLARED_OPS:
            return {
                "ok": False,
                "error": (
                    f"this worker speaks env protocol {PROTOCOL_VERSION}, and the client has not "
                    f"declared it: send {{\"op\": \"ping\", \"protocol\": {PROTOCOL_VERSION}}} "
                    "first (replies carry their float arrays in a binary section that a protocol-1 "
                    "client cannot read; see schemas/env-protocol.md)"
                ),
            }
        try:
            started = time.perf_counter()
            result = handler(req)
            elapsed = time.perf_counter() - started
            if req.get("timing") is True:
                # What the op itself cost inside Python, so a client can tell it from the bridge's.
                result["op_us"] = elapsed * 1e6
            if self.trace is not None:
                entry = {"op": op, "s": elapsed}
                if op in ("reset", "step"):
                    key = "seed" if op == "reset" else "action"
                    entry[key] = req.get(key)
                self.trace.append(entry)
        except RequestError as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # a failing env must not take the worker down
            traceback.print_exc(file=sys.stderr)
            return {"ok": False, "error": f"{op} failed: {type(exc).__name__}: {exc}"}
        return {"ok": True, **result}


def serve(stream, worker):
    while True:
        payload = stream.read_frame()
        if payload is None:
            return
        response = worker.handle(payload)
        try:
            encoded = encode_response(response)
        except ValueError as exc:  # NaN or inf from a blown-up simulation
            encoded = encode_response({"ok": False, "error": f"response not serialisable: {exc}"})
        stream.write_frame(encoded)
        if worker.closing:
            if worker.env is not None:
                worker.env.close()
            return


def main():
    # Private handle on the real stdout for frames; everything else printed goes to stderr.
    frames_out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    os.environ.setdefault("MUJOCO_GL", "disable")
    pin_blas_kernels()
    stream = FrameStream(sys.stdin.buffer, frames_out)
    trace_dir = os.environ.get("DTPIPE_SIM_TRACE")
    worker = SimWorker(trace=bool(trace_dir))
    try:
        serve(stream, worker)
    except (EOFError, OverflowError) as exc:
        print(f"dtpipe_sim.worker: {exc}", file=sys.stderr)
        sys.exit(2)
    except BrokenPipeError:
        sys.exit(0)
    finally:
        if trace_dir:
            path = os.path.join(trace_dir, f"trace-{os.getpid()}.json")
            with open(path + ".tmp", "w") as f:
                json.dump(worker.trace, f)
            os.replace(path + ".tmp", path)
    sys.exit(0)


if __name__ == "__main__":
    main()
