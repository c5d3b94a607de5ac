"""The worker through its real interface: a subprocess speaking framed JSON."""

import json
import os
import select
import struct

import numpy as np
import pytest

from dtpipe_sim.client import WorkerClient

# One-step replay must reproduce the next recorded state this closely (max abs over the
# flattened state without time); measured errors are ~1e-6 (see schemas/env-protocol.md).
REPLAY_TOL = 1e-4

LIFT_OBS_DIMS = {
    "object": 10,
    "robot0_joint_pos": 7,
    "robot0_joint_pos_cos": 7,
    "robot0_joint_pos_sin": 7,
    "robot0_joint_vel": 7,
    "robot0_joint_acc": 7,
    "robot0_eef_pos": 3,
    "robot0_eef_quat": 4,
    "robot0_eef_quat_site": 4,
    "robot0_gripper_qpos": 2,
    "robot0_gripper_qvel": 2,
}


def assert_serving(client):
    assert client.request("ping") == {"ok": True, "protocol": 2}


def rollout(client, seed, steps, rng, rebuild=False):
    """Random-action episode whose gripper closes and opens, with all that replay needs."""
    first = client.call("reset", seed=seed, rebuild=rebuild)
    states, actions, grips, next_obs = [first["state"]], [], [[0.0]], []
    for t in range(steps):
        action = np.clip(rng.normal(0.0, 0.5, 7), -1, 1)
        action[6] = 1.0 if 5 <= t < 20 else -1.0
        step = client.call("step", action=action.tolist())
        actions.append(action.tolist())
        states.append(step["state"])
        grips.append(step["gripper_action"])
        next_obs.append(step["obs"])
    return first["model_xml"], states, actions, grips, next_obs


# ----- framing and errors ------------------------------------------------------------------


def test_ping_and_ops_before_make():
    with WorkerClient() as client:
        assert_serving(client)
        response = client.request("step", action=[0.0] * 7)
        assert response["ok"] is False and "make" in response["error"]
        assert_serving(client)


@pytest.mark.parametrize(
    "payload, message",
    [
        (b"{not json", "not valid UTF-8 JSON"),
        (b"\xff\xfe\x00", "not valid UTF-8 JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b'{"seed": 3}', "lacks a string 'op'"),
        (b'{"op": "fly"}', "unknown op 'fly'"),
        (b'{"op": "step", "action": [0, 0, 0]}', "must have 7 values"),
        (b'{"op": "step", "action": [NaN, 0, 0, 0, 0, 0, 0]}', "non-finite"),
        (b'{"op": "step", "action": "fast"}', "list of numbers"),
        (b'{"op": "reset"}', "'seed'"),
        (b'{"op": "reset", "seed": -1}', "'seed'"),
        (b'{"op": "reset", "seed": 1, "rebuild": "yes"}', "'rebuild'"),
        (b'{"op": "reset_to", "state": [0.0, 1.0]}', "has 2 values"),
        (b'{"op": "make", "task": "stack"}', "unknown task"),
        (b'{"op": "step", "action": [0, 0, 0, 0, 0, 0, 0], "reply": "obs"}', "'reply' must be a list"),
        (b'{"op": "step", "action": [0, 0, 0, 0, 0, 0, 0], "reply": ["obs", "torque"]}',
         "'torque', which 'step' does not reply"),
        (b'{"op": "reset", "seed": 1, "reply": ["reward"]}', "which 'reset' does not reply"),
        (b'{"op": "ping", "protocol": 1}', "the client speaks env protocol 1"),
    ],
)
def test_bad_requests_answer_errors_and_keep_serving(lift_worker, payload, message):
    lift_worker.send_raw(payload)
    response = lift_worker.read_response()
    assert response["ok"] is False
    assert message in response["error"]
    assert_serving(lift_worker)


def test_a_client_that_did_not_declare_its_protocol_is_refused():
    with WorkerClient(declare=False) as client:
        # A protocol-1 client pings without declaring; it learns the worker's protocol.
        assert client.request("ping") == {"ok": True, "protocol": 2}
        for op in ("make", "step", "get_state"):
            response = client.request(op, task="lift")
            assert response["ok"] is False
            assert "speaks env protocol 2" in response["error"]
            assert '{"op": "ping", "protocol": 2}' in response["error"]
        assert client.request("ping", protocol=3)["ok"] is False
        assert client.request("ping", protocol=2) == {"ok": True, "protocol": 2}
        response = client.request("get_state")
        assert response["ok"] is False and "make" in response["error"]  # now served
        assert client.request("close") == {"ok": True}


def test_float_arrays_travel_as_float64_after_the_json(lift_worker):
    lift_worker.call("reset", seed=2)
    lift_worker.send_raw(json.dumps({"op": "step", "action": [0.2] * 7}).encode())
    header = lift_worker.proc.stdout.read(4)
    payload = lift_worker.proc.stdout.read(struct.unpack("<I", header)[0])
    text, binary = payload.split(b"\0", 1)
    head = json.loads(text)
    layout = dict(head["f64"])
    assert layout["state"] == 32 and layout["gripper_action"] == 2
    assert {k[len("obs/"):]: n for k, n in layout.items() if k.startswith("obs/")} == LIFT_OBS_DIMS
    assert len(binary) == 8 * sum(layout.values())
    assert set(head) == {"ok", "reward", "success", "done", "f64"}
    values = np.frombuffer(binary, "<f8")
    names = [name for name, _ in head["f64"]]
    start = sum(n for name, n in head["f64"][: names.index("state")])
    state = values[start : start + 32]
    # The bits the simulator holds: the same state restored gives it back exactly.
    assert lift_worker.call("get_state")["state"] == state.tolist()


def test_a_reply_carries_only_the_fields_asked_for(lift_worker):
    """Evaluation asks `step` for obs, reward, success and done; they are the values of the
    full reply (collection's) for the same seed and actions, bit for bit."""
    eval_fields = ["obs", "reward", "success", "done"]
    rng = np.random.default_rng(4)
    actions = np.clip(rng.normal(0.0, 0.5, (25, 7)), -1, 1).tolist()
    full = [lift_worker.call("reset", seed=6)]
    full += [lift_worker.call("step", action=a) for a in actions]
    lean = [lift_worker.call("reset", seed=6, reply=["obs"])]
    lean += [lift_worker.call("step", action=a, reply=eval_fields) for a in actions]
    assert set(lean[0]) == {"ok", "obs"} and lean[0]["obs"] == full[0]["obs"]
    for f, e in zip(full[1:], lean[1:]):
        assert set(e) == {"ok", *eval_fields}
        assert {k: f[k] for k in eval_fields} == {k: e[k] for k in eval_fields}
    # Asking for nothing is allowed: the step still happens.
    before = lift_worker.call("get_state")["state"]
    assert lift_worker.call("step", action=[0.0] * 7, reply=[]) == {"ok": True}
    assert lift_worker.call("get_state")["state"] != before


def test_non_finite_arrays_are_not_sent():
    from dtpipe_sim.worker import encode_response

    ok = encode_response({"ok": True, "state": np.array([1.0, 2.0]), "obs": {"a": np.ones(3)}})
    assert ok.split(b"\0")[0] == b'{"ok":true,"f64":[["state",2],["obs/a",3]]}'
    with pytest.raises(ValueError, match="obs/a"):
        encode_response({"ok": True, "obs": {"a": np.array([0.0, np.nan])}})


def test_eof_exits_zero_and_close_op_exits_zero():
    client = WorkerClient()
    assert_serving(client)
    assert client.close() == 0
    client = WorkerClient()
    assert client.request("close") == {"ok": True}
    assert client.proc.wait(timeout=10) == 0


def test_a_traced_worker_writes_the_requests_it_served(tmp_path):
    env = {**os.environ, "DTPIPE_SIM_TRACE": str(tmp_path)}
    client = WorkerClient(env=env)
    client.call("make", task="lift")
    client.call("reset", seed=5)
    action = [0.1, 0.0, -0.1, 0.0, 0.0, 0.0, -1.0]
    client.call("step", action=action)
    assert client.request("step", action=[0.0])["ok"] is False  # answered, not traced
    assert client.close() == 0
    (path,) = tmp_path.glob(f"trace-{client.proc.pid}.json")
    trace = json.loads(path.read_text())
    assert [e["op"] for e in trace] == ["ping", "make", "reset", "step"]  # ping: the declaration
    assert trace[2]["seed"] == 5 and trace[3]["action"] == action
    assert all(e["s"] >= 0 for e in trace)
    assert trace[1]["s"] > trace[3]["s"]  # building the env outlasts one step


def test_truncated_frame_exits_two():
    client = WorkerClient()
    client.proc.stdin.write(struct.pack("<I", 100) + b'{"op":')
    client.proc.stdin.close()
    assert client.proc.wait(timeout=10) == 2


def test_crash_and_hang_ops():
    client = WorkerClient()
    client.send_raw(b'{"op": "crash"}')
    assert client.proc.wait(timeout=10) == 3
    assert client.proc.stdout.read() == b""

    client = WorkerClient()
    assert_serving(client)
    client.send_raw(b'{"op": "hang"}')
    readable, _, _ = select.select([client.proc.stdout], [], [], 1.0)
    assert readable == []  # no answer, not even a partial frame
    client.proc.kill()
    client.proc.wait()


# ----- env ops -----------------------------------------------------------------------------


def test_make_lift_matches_robomimic_low_dim_setup(lift_worker):
    made = lift_worker.made
    assert made["action_dim"] == 7
    assert made["obs_keys"] == LIFT_OBS_DIMS
    assert made["state_dim"] == 32
    args = made["env_args"]
    assert set(args) == {"env_name", "env_version", "type", "env_kwargs"}
    assert args["env_name"] == "Lift" and args["type"] == 1
    kwargs = args["env_kwargs"]
    for key, value in {
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "use_object_obs": True,
        "reward_shaping": False,
        "ignore_done": True,
        "control_freq": 20,
        "robots": ["Panda"],
    }.items():
        assert kwargs[key] == value, key
    assert "seed" not in kwargs
    arm = kwargs["controller_configs"]["body_parts"]["right"]
    assert arm["type"] == "OSC_POSE" and arm["input_type"] == "delta"
    assert arm["output_max"] == [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]
    assert lift_worker.call("env_args")["env_args"] == args
    json.dumps(args)  # plain JSON, storable as the HDF5 attribute


def test_same_seed_same_initial_state(lift_worker):
    a = lift_worker.call("reset", seed=11)
    lift_worker.call("step", action=[0.3] * 7)  # disturb everything between the two resets
    b = lift_worker.call("reset", seed=11)
    c = lift_worker.call("reset", seed=12)
    assert a["state"] == b["state"]
    assert a["obs"] == b["obs"]
    assert a["model_xml"] == b["model_xml"]
    assert a["state"] != c["state"]
    assert lift_worker.call("get_state")["state"] == c["state"]
    assert lift_worker.call("model_xml")["model_xml"] == c["model_xml"]


def test_env_args_rebuild_the_same_env(lift_worker):
    expected = lift_worker.call("reset", seed=5)
    with WorkerClient() as other:
        other.call("make", env_args=lift_worker.made["env_args"])
        assert other.call("reset", seed=5)["state"] == expected["state"]
        # A 1.4-style arm-only controller config (older robomimic files) builds the same env.
        old = json.loads(json.dumps(lift_worker.made["env_args"]))
        arm = old["env_kwargs"]["controller_configs"]["body_parts"]["right"]
        arm.pop("gripper")
        old["env_kwargs"]["controller_configs"] = arm
        made = other.call("make", env_args=old)
        assert made["env_args"]["env_kwargs"]["controller_configs"] == arm
        assert other.call("reset", seed=5)["state"] == expected["state"]


def test_step_fields_and_gripper_ramp(lift_worker):
    lift_worker.call("reset", seed=3)
    info = lift_worker.call("info")
    assert info["timestep"] == 0 and info["gripper_speed"] == pytest.approx(0.2)
    step = lift_worker.call("step", action=[0, 0, 0, 0, 0, 0, 1.0])
    assert set(step["obs"]) == set(LIFT_OBS_DIMS)
    assert all(len(step["obs"][k]) == d for k, d in LIFT_OBS_DIMS.items())
    assert step["reward"] == 0.0 and step["success"] is False and step["done"] is False
    assert len(step["state"]) == 32
    assert step["gripper_action"] == pytest.approx([-0.2, 0.2])
    step = lift_worker.call("step", action=[0, 0, 0, 0, 0, 0, 1.0])
    assert step["gripper_action"] == pytest.approx([-0.4, 0.4])
    info = lift_worker.call("info")
    assert info["timestep"] == 2
    names = [e["name"] for e in info["object_layout"]]
    assert names == ["cube_pos", "cube_quat", "gripper_to_cube_pos"]
    assert info["table_height"] == pytest.approx(0.8)
    assert "target_bin_pos" not in info


def test_one_step_replay_matches_next_state(lift_worker):
    xml, states, actions, grips, next_obs = rollout(lift_worker, 21, 30, np.random.default_rng(0))
    worst_state, worst_obs = 0.0, 0.0
    for t in (0, 4, 7, 12, 19, 22, 29):
        obs = lift_worker.call(
            "reset_to", state=states[t], model_xml=xml, initial_state=states[0], gripper_action=grips[t]
        )["obs"]
        assert set(obs) == set(LIFT_OBS_DIMS)
        step = lift_worker.call("step", action=actions[t])
        worst_state = max(worst_state, np.max(np.abs(np.subtract(step["state"], states[t + 1])[1:])))
        for key, value in step["obs"].items():
            worst_obs = max(worst_obs, np.max(np.abs(np.subtract(value, next_obs[t][key]))))
    assert worst_state < REPLAY_TOL
    # Joint accelerations amplify state differences by about 1/dt; the rest is ~1e-6.
    assert worst_obs < 100 * REPLAY_TOL


def test_rebuilt_reset_makes_every_step_replay_exactly(lift_worker):
    """After a reset with `rebuild`, the episode runs in the sim its model_xml compiles to, so
    reset_to + step, in order and with the model rebuilt at the first step only (MuJoCo's
    solver warm start, held by no state, then carries over as it did while recording),
    reproduce each recorded state and obs bit for bit."""
    plain = lift_worker.call("reset", seed=24)
    xml, states, actions, grips, next_obs = rollout(
        lift_worker, 24, 30, np.random.default_rng(3), rebuild=True
    )
    # The same episode start: the rebuild changes the sim, not the state or the model file.
    assert states[0] == plain["state"] and xml == plain["model_xml"]
    for t in range(30):
        model = {"model_xml": xml} if t == 0 else {}
        lift_worker.call(
            "reset_to", state=states[t], initial_state=states[0], gripper_action=grips[t], **model
        )
        step = lift_worker.call("step", action=actions[t])
        assert step["state"] == states[t + 1], f"step {t}"
        assert step["obs"] == next_obs[t], f"step {t}"


def test_replay_without_gripper_resync_diverges(lift_worker):
    """The gripper ramp is hidden state: without it a step taken while the gripper moves
    does not replay (this guards the test above against passing vacuously)."""
    xml, states, actions, grips, _ = rollout(lift_worker, 22, 10, np.random.default_rng(1))
    t = 7  # gripper closing since t = 5
    lift_worker.call("reset_to", state=states[t], model_xml=xml, initial_state=states[0])
    step = lift_worker.call("step", action=actions[t])
    assert np.max(np.abs(np.subtract(step["state"], states[t + 1])[1:])) > 100 * REPLAY_TOL


def test_reset_to_without_model_and_bad_fields(lift_worker):
    first = lift_worker.call("reset", seed=8)
    lift_worker.call("step", action=[0.5, 0, 0, 0, 0, 0, -1])
    obs = lift_worker.call("reset_to", state=first["state"])["obs"]
    assert obs["robot0_eef_pos"] == pytest.approx(first["obs"]["robot0_eef_pos"], abs=1e-9)
    assert lift_worker.call("get_state")["state"] == first["state"]
    bad = lift_worker.request("reset_to", state=first["state"], gripper_action=[0, 0, 0])
    assert bad["ok"] is False and "gripper_action" in bad["error"]
    bad = lift_worker.request("reset_to", state=first["state"], initial_state=[0.0])
    assert bad["ok"] is False and "initial_state" in bad["error"]
    assert_serving(lift_worker)


def test_step_obs_describe_the_state_after_the_step(can_worker):
    """obs must be a function of the returned state (robomimic's datasets are): compare a
    step's obs with the obs that reset_to computes for the same state."""
    can_worker.call("reset", seed=9)
    for _ in range(6):
        step = can_worker.call("step", action=[1.0, 0.5, 0.2, 0, 0, 0, 1])
    again = can_worker.call("reset_to", state=step["state"])["obs"]
    for key in ("object", "robot0_eef_pos", "robot0_joint_pos", "robot0_joint_vel"):
        assert np.max(np.abs(np.subtract(step["obs"][key], again[key]))) < 1e-9, key


def test_can_reset_obs_info_and_state(can_worker):
    made = can_worker.made
    assert made["env_args"]["env_name"] == "PickPlaceCan"
    assert made["state_dim"] == 71 and made["obs_keys"]["object"] == 14
    reset = can_worker.call("reset", seed=4)
    info = can_worker.call("info")
    layout = {e["name"]: e for e in info["object_layout"]}
    rel = layout["Can_to_robot0_eef_pos"]
    rel_value = reset["obs"]["object"][rel["offset"] : rel["offset"] + rel["dim"]]
    assert np.linalg.norm(rel_value) > 0.05  # filled in, not the zeros of a single update
    pos = layout["Can_pos"]
    can_pos = reset["obs"]["object"][pos["offset"] : pos["offset"] + 3]
    assert can_pos[2] > info["target_bin_pos"][2]  # resting in a bin, above the bins' floor level
    assert len(info["target_bin_pos"]) == 3
    assert can_worker.call("reset", seed=4)["state"] == reset["state"]


def test_can_one_step_replay(can_worker):
    xml, states, actions, grips, next_obs = rollout(can_worker, 23, 12, np.random.default_rng(2))
    for t in (0, 6, 11):
        can_worker.call(
            "reset_to", state=states[t], model_xml=xml, initial_state=states[0], gripper_action=grips[t]
        )
        step = can_worker.call("step", action=actions[t])
        assert np.max(np.abs(np.subtract(step["state"], states[t + 1])[1:])) < REPLAY_TOL
        for key, value in step["obs"].items():
            assert np.max(np.abs(np.subtract(value, next_obs[t][key]))) < 100 * REPLAY_TOL, key


# ----- the same episode on any CPU -----------------------------------------------------------


def test_the_blas_pin_keeps_the_users_choice_and_needs_avx2_and_fma():
    from dtpipe_sim.worker import pinned_blas_environment

    flags = ["sse2", "avx", "avx2", "fma", "avx512f"]
    assert pinned_blas_environment({}, "x86_64", flags) == {"OPENBLAS_CORETYPE": "Haswell"}
    assert pinned_blas_environment({"OPENBLAS_CORETYPE": "Zen"}, "x86_64", flags) == {}
    assert pinned_blas_environment({}, "x86_64", ["sse2", "avx"]) == {}
    assert pinned_blas_environment({}, "aarch64", flags) == {}


def test_an_episode_does_not_depend_on_the_machines_blas_kernels():
    """A worker left to itself steps an episode bit for bit as one told to use OpenBLAS's
    Haswell kernels (what an AVX2 machine picks by itself). On an AVX-512 machine OpenBLAS
    would otherwise choose its AVX-512 kernels, and the states differ from the first step."""
    from dtpipe_sim.worker import cpu_flags

    if not {"avx2", "fma"} <= set(cpu_flags()):
        pytest.skip("the pin applies to x86-64 machines with AVX2 and FMA")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    runs = []
    for coretype in (None, "Haswell"):
        child_env = dict(env, **({"OPENBLAS_CORETYPE": coretype} if coretype else {}))
        with WorkerClient(env=child_env) as client:
            client.call("make", task="lift")
            _, states, _, _, next_obs = rollout(client, 31, 20, np.random.default_rng(5))
            runs.append((states, next_obs))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] == runs[1][1]
