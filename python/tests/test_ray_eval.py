"""Evaluation on Ray (`python -m dtpipe_sim.ray_eval`) against a real local cluster, started by
this module on 127.0.0.1 with 2 CPUs and stopped after: the Ray run gives the same episodes
(seeds, successes, steps, returns) as the same shard layout run on this machine without Ray; a
Ray worker killed mid-shard has its shard re-run, with no episode missing or counted twice; a
shard that fails for a reason a rerun cannot fix stops the driver with that shard's message."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dtpipe_cli import DTPIPE, dtpipe, lift_policy
from dtpipe_sim.ray_eval import EvalSpec, LocalCluster, pids_matching, shard_ranges


@pytest.fixture(scope="module")
def cluster():
    """A one-node Ray cluster of 2 CPUs on 127.0.0.1; yields the address and the environment a
    driver needs to reach it."""
    with LocalCluster(num_cpus=2) as c:
        yield {"address": c.address, "env": {**c.env, "DTPIPE_BIN": DTPIPE}, "temp": c.temp}


def parent_of(pid):
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[1])


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    return lift_policy(tmp_path_factory.mktemp("ray-policy"))


def ray_eval(cluster, *args, check=True, background=False):
    cmd = [sys.executable, "-m", "dtpipe_sim.ray_eval", "--address", cluster["address"], *map(str, args)]
    if background:
        return subprocess.Popen(cmd, env=cluster["env"], stderr=subprocess.PIPE, text=True)
    proc = subprocess.run(cmd, env=cluster["env"], capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def local_run(spec, policy, shard_size, tmp):
    """The same shards run one after another on this machine without Ray, merged by dtpipe."""
    shards = []
    for a, b in shard_ranges(spec.episodes, shard_size):
        report = tmp / f"local-{a}-{b}.json"
        subprocess.run(spec.command(DTPIPE, policy, (a, b), report), check=True,
                       env={**os.environ, "DTPIPE_LOG": "warn"}, stdout=subprocess.DEVNULL)
        shards.append(report)
    merged = tmp / "local.json"
    dtpipe("eval", "--merge", *shards, "--report", merged)
    return json.loads(merged.read_text())


def episode_rows(report):
    keys = ("episode", "seed", "success", "steps", "return", "target_rtg", "final_rtg")
    return [[{k: e[k] for k in keys} for e in r["episodes"]] for r in report["results"]]


def summary(report):
    keys = ("target", "target_rtg", "requested", "finished", "successes", "success_ci95")
    return [{k: r[k] for k in keys} for r in report["results"]]


def test_ray_run_equals_the_same_shards_run_here(cluster, tmp_path):
    # The scripted mh-worse operator succeeds on some starts and not others, in varying steps:
    # rows that differ between episodes, so a shuffled or re-seeded episode shows.
    spec = EvalSpec(episodes=8, workers=1, scripted=("lift", "mh-worse"), flags={"seed": 5, "horizon": 120})
    ray_eval(cluster, "--scripted", "lift:mh-worse", "--episodes", 8, "--shard-size", 3,
             "--workers-per-shard", 1, "--seed", 5, "--horizon", 120, "--report", tmp_path / "ray.json")
    on_ray = json.loads((tmp_path / "ray.json").read_text())
    here = local_run(spec, None, 3, tmp_path)
    assert [e["episode"] for e in on_ray["results"][0]["episodes"]] == list(range(8))
    assert episode_rows(on_ray) == episode_rows(here)
    assert summary(on_ray) == summary(here)
    steps = {e["steps"] for e in on_ray["results"][0]["episodes"]}
    assert len(steps) > 1, "every episode took the same steps: the comparison shows nothing"
    assert on_ray["complete"] and on_ray["workers"] == 3  # three shards of one worker


def test_ray_policy_run_names_the_policy_as_given(cluster, policy, tmp_path):
    spec = EvalSpec(episodes=4, workers=1, flags={"seed": 2, "horizon": 15})
    ray_eval(cluster, "--policy", policy, "--episodes", 4, "--shard-size", 2, "--workers-per-shard", 1,
             "--seed", 2, "--horizon", 15, "--report", tmp_path / "ray.json")
    on_ray = json.loads((tmp_path / "ray.json").read_text())
    here = local_run(spec, policy, 2, tmp_path)
    assert episode_rows(on_ray) == episode_rows(here)
    assert on_ray["agent"]["policy"] == str(policy) == on_ray["policy"]["path"]
    assert on_ray["policy"]["sha256"] == here["policy"]["sha256"]


def test_a_worker_killed_mid_shard_has_its_shard_rerun(cluster, policy, tmp_path):
    report = tmp_path / "ray.json"
    driver = ray_eval(cluster, "--policy", policy, "--episodes", 6, "--shard-size", 3,
                      "--workers-per-shard", 1, "--seed", 3, "--horizon", 60, "--report", report,
                      background=True)
    marker = "--episodes-range 0:3"
    deadline = time.monotonic() + 120

    def shard_eval_pids():
        return [p for p in pids_matching(marker) if "dtpipe" in Path(f"/proc/{p}/cmdline").read_text()]

    while not (first := shard_eval_pids()):
        assert driver.poll() is None, driver.stderr.read()
        assert time.monotonic() < deadline, "shard 0:3 never started"
        time.sleep(0.1)
    victim = first[0]
    # Mid-shard: its env worker is up and stepping.
    while not any(parent_of(p) == victim for p in pids_matching("dtpipe_sim.worker")):
        assert time.monotonic() < deadline, "shard 0:3's env worker never started"
        time.sleep(0.1)
    time.sleep(1.0)
    ray_worker = parent_of(victim)
    assert "ray::" in Path(f"/proc/{ray_worker}/cmdline").read_text() or "default_worker" in \
        Path(f"/proc/{ray_worker}/cmdline").read_text()
    os.kill(ray_worker, signal.SIGKILL)
    # Ray starts the shard again in a fresh worker.
    while not [p for p in shard_eval_pids() if p != victim]:
        assert driver.poll() is None, driver.stderr.read()
        assert time.monotonic() < deadline, "shard 0:3 was not re-run"
        time.sleep(0.1)
    assert driver.wait(timeout=180) == 0, driver.stderr.read()
    assert not Path(f"/proc/{victim}").exists(), "the killed worker's dtpipe eval outlived it"
    on_ray = json.loads(report.read_text())
    rows = on_ray["results"][0]["episodes"]
    assert [e["episode"] for e in rows] == list(range(6))  # none missing, none twice
    here = local_run(EvalSpec(episodes=6, workers=1, flags={"seed": 3, "horizon": 60}), policy, 3, tmp_path)
    assert episode_rows(on_ray) == episode_rows(here)


def test_a_shard_that_cannot_succeed_stops_the_driver_with_its_message(cluster, tmp_path):
    bad = tmp_path / "not-a-policy.onnx"
    bad.write_bytes(b"this is not an ONNX file")
    report = tmp_path / "ray.json"
    proc = ray_eval(cluster, "--policy", bad, "--episodes", 2, "--shard-size", 1,
                    "--workers-per-shard", 1, "--report", report, check=False)
    assert proc.returncode == 1
    assert "dtpipe eval exited with" in proc.stderr and "not-a-policy.onnx" in proc.stderr
    assert not report.exists()


def test_shards_tile_the_episodes():
    assert shard_ranges(7, 3) == [(0, 3), (3, 6), (6, 7)]
    assert shard_ranges(3, 5) == [(0, 3)]
    with pytest.raises(ValueError):
        shard_ranges(0, 2)
