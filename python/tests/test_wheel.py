"""The Python wheel of the runtime (`crates/dtpipe-py`, installed into the venv by the set-up):
its actions equal the Rust runtime's (`dtpipe act`) bit for bit, one episode at a time and in
batches; bad observations, bad files and wrong dtypes raise with the runtime's messages; a long
loop does not grow memory; and the wheel installs and runs in a fresh venv without torch."""

import json
import os
import subprocess
import sys
import venv

import numpy as np
import pytest

import dtpipe_runtime as dr

from dtpipe_cli import REPO, dtpipe, tiny_policy


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """A tiny DT-4 (GMM) and a naive BC (Gaussian), trained on a synthetic set and exported."""
    tmp = tmp_path_factory.mktemp("wheel")
    return {name: tiny_policy(tmp, name, method, k) for name, method, k in [("dt", "dt", 4), ("bc", "bc", 1)]}


def episodes_for(policy, n=4, steps=9, seed=0):
    """Observations near the training data's scale, rewards with a success bonus, per-episode
    targets and seeds (one in mode selection, one with the component mean)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        obs = rng.normal(0.0, 1.0, size=(steps + i, policy.obs_dim)).astype(np.float32)
        rewards = np.zeros(steps + i, dtype=np.float32)
        rewards[-1] = 480.0 - i
        eps.append({
            "obs": obs, "rewards": rewards, "target": ["p95", 300.5, "p50"][i % 3],
            "seed": 7 + i, "sample": i != 2, "select": "component-mean" if i == 3 else None,
        })
    return eps


def rust_actions(path, eps, tmp_path):
    request = {"episodes": [
        {"obs": e["obs"].tolist(), "rewards": e["rewards"].tolist(), "target": e["target"],
         "seed": e["seed"], "sample": e["sample"],
         **({"select": e["select"]} if e["select"] else {})}
        for e in eps
    ]}
    (tmp_path / "in.json").write_text(json.dumps(request))
    dtpipe("act", "--policy", path, "--input", tmp_path / "in.json", "--output", tmp_path / "out.json")
    actions = json.loads((tmp_path / "out.json").read_text())["actions"]
    return [np.asarray(a, dtype=np.float32) for a in actions]


@pytest.mark.parametrize("name", ["dt", "bc"])
def test_actions_equal_the_rust_runtimes_bit_for_bit(policies, name, tmp_path):
    policy = dr.Policy.load(policies[name])
    eps = episodes_for(policy)
    want = rust_actions(policies[name], eps, tmp_path)

    # One episode at a time, float32 observations.
    for e, expected in zip(eps, want):
        episode = policy.episode(target=e["target"], seed=e["seed"], sample=e["sample"],
                                 select=e["select"])
        got = []
        for obs, reward in zip(e["obs"], e["rewards"]):
            action = episode.act(obs)
            assert action.dtype == np.float32 and action.shape == (policy.action_dim,)
            got.append(action)
            episode.observe_reward(float(reward))
        assert np.array_equal(np.stack(got), expected), name
        assert episode.steps == len(e["obs"])

    # The same episodes in batches (the ones still running at each step), float64 input.
    live = [policy.episode(target=e["target"], seed=e["seed"], sample=e["sample"], select=e["select"])
            for e in eps]
    got = [[] for _ in eps]
    for t in range(max(len(e["obs"]) for e in eps)):
        idx = [i for i, e in enumerate(eps) if t < len(e["obs"])]
        obs = np.stack([eps[i]["obs"][t] for i in idx]).astype(np.float64)
        actions = policy.act_batch([live[i] for i in idx], obs)
        assert actions.shape == (len(idx), policy.action_dim) and actions.dtype == np.float32
        for row, i in zip(actions, idx):
            got[i].append(row)
            live[i].observe_reward(float(eps[i]["rewards"][t]))
    for g, expected in zip(got, want):
        assert np.array_equal(np.stack(g), expected), name


def test_the_metadata_and_targets(policies):
    policy = dr.Policy.load(policies["dt"], threads=2)
    meta = policy.metadata
    assert meta["context"] == 4 == policy.context
    assert meta["obs_dim"] == policy.obs_dim == sum(d for _, d in policy.obs_keys)
    assert meta["prev_action"] == "episode"
    episode = policy.episode(target="p95")
    assert episode.target_return == pytest.approx(meta["target_returns"][95])
    assert policy.episode(target=123.5).rtg == 123.5
    episode.observe_reward(10.0)
    assert episode.rtg == pytest.approx(meta["target_returns"][95] - 10.0)
    assert "K=4" in repr(policy)


def test_bad_input_raises_with_the_runtimes_message(policies, tmp_path):
    policy = dr.Policy.load(policies["dt"])
    episode = policy.episode()
    with pytest.raises(ValueError, match=f"{policy.obs_dim}"):
        episode.act(np.zeros(policy.obs_dim + 1, dtype=np.float32))
    bad = np.zeros(policy.obs_dim, dtype=np.float32)
    bad[2] = np.nan
    with pytest.raises(ValueError, match="not finite|non-finite|NaN"):
        episode.act(bad)
    assert episode.steps == 0, "a refused step changed the episode"
    with pytest.raises(TypeError, match="float32 or float64 numpy array, got a int64 array"):
        episode.act(np.zeros(policy.obs_dim, dtype=np.int64))
    with pytest.raises(TypeError, match="got a list"):
        episode.act([0.0] * policy.obs_dim)
    with pytest.raises(ValueError, match="p<0..100>"):
        policy.episode(target="p200")
    with pytest.raises(ValueError, match="unknown action selection `median`.*component-mean"):
        policy.episode(select="median")
    with pytest.raises(ValueError, match="give one of them"):
        policy.episode(select="component-mean", sample=False)
    with pytest.raises(ValueError, match="2 episodes but 1 rows"):
        policy.act_batch([policy.episode(), policy.episode()], np.zeros((1, policy.obs_dim)))
    same = policy.episode()
    with pytest.raises(ValueError, match="given twice"):
        policy.act_batch([same, same], np.zeros((2, policy.obs_dim)))
    other = dr.Policy.load(policies["dt"])
    with pytest.raises(ValueError, match="another Policy"):
        policy.act_batch([other.episode()], np.zeros((1, policy.obs_dim)))

    not_onnx = tmp_path / "notes.onnx"
    not_onnx.write_bytes(b"this is not a model")
    with pytest.raises(dr.NotAPolicyError, match="notes.onnx"):
        dr.Policy.load(not_onnx)
    with pytest.raises(OSError, match="missing.onnx"):
        dr.Policy.load(tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match="threads"):
        dr.Policy.load(policies["dt"], threads=0)


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_a_long_loop_does_not_grow_memory(policies):
    policy = dr.Policy.load(policies["dt"])
    obs = np.random.default_rng(1).normal(size=policy.obs_dim).astype(np.float32)
    episode = policy.episode(seed=1)
    for _ in range(200):
        episode.act(obs)
    before = rss_bytes()
    for _ in range(1000):
        episode.act(obs)
        episode.observe_reward(0.0)
    grown = rss_bytes() - before
    assert grown < 4 * 2**20, f"RSS grew by {grown / 2**20:.1f} MiB over 1000 act calls"


def test_the_wheel_runs_in_a_fresh_venv_without_torch(policies, tmp_path):
    wheels = sorted((REPO / ".deps" / "wheels").glob("dtpipe_runtime-*.whl"), key=os.path.getmtime)
    assert wheels, "no wheel in .deps/wheels: run `bash scripts/setup.sh`"
    env_dir = tmp_path / "fresh"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    subprocess.run([python, "-m", "pip", "install", "-q", str(wheels[-1])], check=True)
    script = (
        "import sys, numpy as np, dtpipe_runtime as dr\n"
        f"p = dr.Policy.load({str(policies['dt'])!r})\n"
        "a = p.episode(seed=3).act(np.zeros(p.obs_dim, dtype=np.float32))\n"
        "assert a.shape == (p.action_dim,)\n"
        "assert 'torch' not in sys.modules and 'onnxruntime' not in sys.modules\n"
        "print('ok', a.dtype)\n"
    )
    out = subprocess.run([python, "-c", script], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "ok float32"
    listed = subprocess.run([python, "-m", "pip", "list"], check=True, capture_output=True, text=True)
    assert "torch" not in listed.stdout and "onnxruntime" not in listed.stdout


@pytest.fixture(scope="module")
def lift_policy(tmp_path_factory):
    """A tiny DT-3 on a few collected robosuite Lift demos (its env_args are a real env's)."""
    tmp = tmp_path_factory.mktemp("lift")
    dtpipe("collect", "--task", "lift", "--tier", "ph", "--episodes", 2, "--seed", 21,
           "--workers", 1, "--output", tmp / "ph.hdf5")
    dtpipe("preprocess", "--input", f"ph={tmp / 'ph.hdf5'}", "--output", tmp / "data",
           "--context", "3", "--valid-fraction", 0.5)
    dtpipe("train", "--data", tmp / "data", "--out", tmp / "run", "--context", 3, "--preset",
           "tiny", "--steps", 5, "--batch", 8, "--warmup-steps", 1, "--threads", 1)
    dtpipe("export-onnx", "--run", tmp / "run", "--checkpoint", "last", "--output", tmp / "dt3.onnx")
    return tmp / "dt3.onnx"


def test_the_readme_robosuite_loop_runs(lift_policy):
    sys.path.insert(0, str(REPO / "python" / "examples"))
    try:
        import robosuite_loop
    finally:
        sys.path.pop(0)
    success, steps = robosuite_loop.run(lift_policy, seed=5, horizon=15)
    assert steps == (success or 15)


def test_an_episode_trace_follows_the_episode(lift_policy):
    sys.path.insert(0, str(REPO / "python" / "examples"))
    try:
        import trace_episode
    finally:
        sys.path.pop(0)
    rows, success = trace_episode.trace(lift_policy, seed=2**31 + 5, sample=False, horizon=12)
    assert len(rows) == (success or 12)
    assert [r[0] for r in rows] == list(range(1, len(rows) + 1))
    assert all(len(r[1]) == 3 and -1.0 <= r[2] <= 1.0 and len(r[3]) == 3 for r in rows)
    # The mode is deterministic: the same start gives the same trace.
    again, _ = trace_episode.trace(lift_policy, seed=2**31 + 5, sample=False, horizon=12)
    assert all(np.array_equal(a[1], b[1]) and np.array_equal(a[3], b[3]) for a, b in zip(rows, again))
