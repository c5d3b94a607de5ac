"""The dtpipe binary the Python tests drive: $DTPIPE_BIN (scripts/test.sh sets it), else the
workspace's debug build."""

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DTPIPE = os.environ.get("DTPIPE_BIN", str(REPO / "target" / "debug" / "dtpipe"))


def dtpipe(*args):
    """Runs `dtpipe ARGS…` quietly, raising on a non-zero exit."""
    subprocess.run([DTPIPE, *map(str, args)], check=True, env={**os.environ, "DTPIPE_LOG": "warn"})


def tiny_policy(tmp, name="dt", method="dt", context=4, demos=8, seed=3):
    """A tiny policy trained for a few steps on a synthetic set and exported: enough to drive
    the runtime and the evaluation end to end, not to succeed."""
    tmp = Path(tmp)
    data = tmp / f"data-{seed}"
    if not data.exists():
        dtpipe("synth", "--tier", "mh", "--demos", demos, "--seed", seed, "--output", tmp / f"mh-{seed}.hdf5")
        dtpipe("preprocess", "--input", tmp / f"mh-{seed}.hdf5", "--output", data, "--context", "1,4")
    run = tmp / f"run-{name}"
    dtpipe(
        "train", "--data", data, "--out", run, "--method", method, "--context", context,
        "--preset", "tiny", "--steps", 30, "--batch", 16, "--warmup-steps", 2,
        "--eval-every", 30, "--checkpoint-every", 30, "--threads", 1,
    )
    out = tmp / f"{name}.onnx"
    dtpipe("export-onnx", "--run", run, "--checkpoint", "last", "--output", out)
    return out


def lift_policy(tmp, name="lift-dt3", steps=4):
    """A tiny DT-3 on two collected robosuite Lift demos, exported: a policy `dtpipe eval` can
    run in the real env (it does not succeed; episodes run to the horizon)."""
    tmp = Path(tmp)
    demos = tmp / "lift-ph.hdf5"
    data = tmp / "lift-data"
    if not data.exists():
        dtpipe("collect", "--task", "lift", "--tier", "ph", "--episodes", 2, "--seed", 11,
               "--horizon", 150, "--workers", 1, "--output", demos)
        dtpipe("preprocess", "--input", demos, "--output", data, "--context", "1,3")
    run = tmp / f"run-{name}"
    dtpipe(
        "train", "--data", data, "--out", run, "--context", 3, "--preset", "tiny",
        "--steps", steps, "--batch", 16, "--warmup-steps", 2, "--eval-every", steps,
        "--checkpoint-every", steps, "--threads", 1,
    )
    out = tmp / f"{name}.onnx"
    dtpipe("export-onnx", "--run", run, "--checkpoint", "last", "--output", out)
    return out
