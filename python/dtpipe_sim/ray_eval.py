"""Evaluation across machines: one `dtpipe eval` cut into episode shards, each run as a Ray task.

    python -m dtpipe_sim.ray_eval --address HEAD:6379 --policy policy.onnx --episodes 200 \\
        --shard-size 25 --workers-per-shard 2 --report out/eval.json

Each shard is the existing Rust evaluation, `dtpipe eval --episodes-range A:B`, run by a Ray
task on whichever node has `--workers-per-shard` CPUs free; the driver merges the shard reports
with `dtpipe eval --merge`. So a shard's episodes are exactly the ones a single machine would
run for the same range (episode i's env seed and sampling seed follow i alone), and the merged
report is the one `dtpipe eval` itself would write for that shard layout. Running the wheel's
policy inside the Ray worker instead would put a second episode loop (context window, RTG
bookkeeping, retries after env faults) beside the Rust one, which is the kind of copy that
drifts.

Tasks rather than actors: a shard holds no state between calls, and Ray re-runs a task whose
worker process or node dies (`max_retries`). A shard whose `dtpipe eval` is killed by a signal
is re-run too; one that exits with an error (a bad policy, a bad flag) is not, since it would
fail the same way again, and the driver stops with that shard's message.

What every node needs: this project's venv (`scripts/setup.sh`) at the same path, with Ray
started from it, and the `dtpipe` binary (`--dtpipe`, the same path on every node). Nothing
else is shared: the policy travels through Ray's object store and each report comes back as text.

This module is not a scheduler: placement, retries and node failures are Ray's.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

# `dtpipe eval` flags a shard passes through unchanged (each takes one value).
PASSTHROUGH_FLAGS = (
    "seed",
    "horizon",
    "target_rtg",
    "env_source",
    "policy_threads",
    "timeout",
    "max_retries",
    "batching",
    "select",
)


class ShardKilled(RuntimeError):
    """A shard's `dtpipe eval` died from a signal: Ray re-runs the shard."""


class ShardFailed(RuntimeError):
    """A shard's `dtpipe eval` exited with an error: not re-run (it would fail again)."""


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation as `dtpipe eval` flags, shared by every shard and by local reruns."""

    episodes: int
    workers: int = 1
    mode: bool = False
    # The scripted collection controllers instead of a policy: (task, skill preset).
    scripted: tuple | None = None
    flags: dict = field(default_factory=dict)

    def command(self, dtpipe, policy, episodes_range, report, python=None):
        """The `dtpipe eval` command line of one shard: the driver's tasks, the tests' local
        reference runs and the benchmark all build it here. `policy` is None when scripted."""
        a, b = episodes_range
        if self.scripted is not None:
            task, skill = self.scripted
            agent = ["--scripted", "--task", task, "--skill", skill]
        else:
            agent = ["--policy", str(policy)]
        cmd = [
            str(dtpipe), "eval", *agent, "--episodes", str(self.episodes),
            "--episodes-range", f"{a}:{b}", "--workers", str(self.workers),
            "--report", str(report),
        ]
        if python is not None:
            cmd += ["--python", str(python)]
        if self.mode:
            cmd.append("--mode")
        for name in PASSTHROUGH_FLAGS:
            value = self.flags.get(name)
            if value is not None:
                cmd += ["--" + name.replace("_", "-"), str(value)]
        return cmd


def shard_ranges(episodes: int, shard_size: int):
    """Episode ranges [a, b) of at most `shard_size` episodes that tile 0..episodes."""
    if episodes < 1:
        raise ValueError("--episodes must be at least 1")
    if shard_size < 1:
        raise ValueError("--shard-size must be at least 1")
    return [(a, min(a + shard_size, episodes)) for a in range(0, episodes, shard_size)]


def _die_with_parent():
    """In the child, before exec: SIGKILL it when the Ray worker that started it dies, so a
    killed worker leaves no orphan evaluation behind (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    except OSError:
        pass


def run_shard_command(cmd, episodes_range, label):
    """Runs one shard's `dtpipe eval`, raising ShardKilled or ShardFailed as described above."""
    env = {**os.environ, "DTPIPE_LOG": os.environ.get("DTPIPE_LOG", "warn")}
    env.setdefault("MUJOCO_GL", "disable")
    proc = subprocess.run(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
        preexec_fn=_die_with_parent,
    )
    a, b = episodes_range
    if proc.returncode < 0:
        raise ShardKilled(f"shard {a}:{b} on {label}: dtpipe eval killed by signal {-proc.returncode}")
    if proc.returncode != 0:
        tail = proc.stderr.decode(errors="replace").strip()[-2000:]
        raise ShardFailed(f"shard {a}:{b} on {label}: dtpipe eval exited with {proc.returncode}:\n{tail}")


def run_shard(policy_bytes, policy_name, spec, episodes_range, dtpipe):
    """The Ray task: the policy into a private temporary directory, one `dtpipe eval` of the
    range with this worker's Python (the node's venv), the report back as text."""
    label = f"{socket.gethostname()} (pid {os.getpid()})"
    with tempfile.TemporaryDirectory(prefix="dtpipe-shard-") as tmp:
        policy = None
        if policy_bytes is not None:
            policy = Path(tmp) / policy_name
            policy.write_bytes(policy_bytes)
        report = Path(tmp) / "report.json"
        cmd = spec.command(dtpipe, policy, episodes_range, report, python=sys.executable)
        run_shard_command(cmd, episodes_range, label)
        return {"range": list(episodes_range), "node": label, "report": report.read_text()}


def merge_reports(dtpipe, shard_texts, policy_path, report, overwrite=False):
    """Writes the shards' merged report with `dtpipe eval --merge` (atomic, refuses shards of
    different evaluations). Each shard names the policy by its node-local temporary copy; the
    driver's path replaces it first, so the merged report names the file the user gave."""
    with tempfile.TemporaryDirectory(prefix="dtpipe-merge-") as tmp:
        paths = []
        for i, text in enumerate(shard_texts):
            shard = json.loads(text)
            if policy_path is not None:
                shard["agent"]["policy"] = str(policy_path)
                if isinstance(shard.get("policy"), dict):
                    shard["policy"]["path"] = str(policy_path)
            path = Path(tmp) / f"shard-{i:04}.json"
            path.write_text(json.dumps(shard))
            paths.append(str(path))
        cmd = [str(dtpipe), "eval", "--merge", *paths, "--report", str(report)]
        if overwrite:
            cmd.append("--overwrite")
        subprocess.run(cmd, check=True, env={**os.environ, "DTPIPE_LOG": "warn"})


class LocalCluster:
    """A one-node Ray cluster on 127.0.0.1 for tests and benchmarks: `ray start --head --block`
    in its own session, with its own token and temp dir, stopped (with everything it started)
    on exit. `env` is what a driver process needs to reach it."""

    def __init__(self, num_cpus=2, startup_s=120):
        self.num_cpus = num_cpus
        self.startup_s = startup_s

    def __enter__(self):
        import secrets

        ray_cli = str(Path(sys.executable).parent / "ray")
        self.temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # Ray's socket paths are short
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        self.env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32)}
        self.head = subprocess.Popen(
            [ray_cli, "start", "--head", "--block", "--port", str(port),
             "--num-cpus", str(self.num_cpus), "--node-ip-address", "127.0.0.1",
             "--temp-dir", self.temp, "--include-dashboard", "false", "--disable-usage-stats",
             "--object-store-memory", str(100 * 2**20)],
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        deadline = time.monotonic() + self.startup_s
        while subprocess.run([ray_cli, "status", "--address", self.address], env=self.env,
                             capture_output=True).returncode != 0:
            if self.head.poll() is not None:
                self.__exit__(None, None, None)
                raise RuntimeError("ray start --head exited")
            if time.monotonic() > deadline:
                self.__exit__(None, None, None)
                raise RuntimeError(f"the Ray head did not come up in {self.startup_s} s")
            time.sleep(1)
        return self

    def __exit__(self, *exc):
        if self.head.poll() is None:
            os.killpg(self.head.pid, signal.SIGTERM)
            try:
                self.head.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(self.head.pid, signal.SIGKILL)
                self.head.wait()
        for pid in pids_matching(self.temp):  # anything the cluster started that outlived it
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(self.temp, ignore_errors=True)
        return False


def pids_matching(text):
    """Processes whose command line contains `text` (Linux /proc), this one excluded."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmdline:
                out.append(int(entry.name))
    return out


def _log(msg):
    print(f"[ray-eval] {msg}", file=sys.stderr, flush=True)


def evaluate(address, dtpipe, policy, spec, shard_size, report, overwrite=False,
             shard_retries=3, max_in_flight=None, remote_dtpipe=None):
    """Runs every shard on the Ray cluster at `address` and writes the merged report. Returns
    the per-shard outcomes (range, node, seconds from submission to result)."""
    import ray

    if (policy is None) == (spec.scripted is None):
        raise ValueError("give a policy or a scripted agent, not both or neither")
    if policy is not None:
        policy = Path(policy)
        if not policy.is_file():
            raise FileNotFoundError(f"{policy}: no such policy file")
    if Path(report).exists() and not overwrite:
        raise FileExistsError(f"{report} exists (pass --overwrite to replace it)")
    ranges = shard_ranges(spec.episodes, shard_size)
    ray.init(address=address, logging_level="warning", log_to_driver=False)
    try:
        policy_ref = ray.put(policy.read_bytes()) if policy is not None else None
        policy_name = policy.name if policy is not None else None
        task = ray.remote(run_shard).options(
            num_cpus=spec.workers,
            max_retries=shard_retries,
            retry_exceptions=[ShardKilled],
        )
        pending = list(ranges)
        in_flight = {}
        done = {}
        limit = max_in_flight or len(ranges)
        started = time.monotonic()
        submitted_at = {}
        while pending or in_flight:
            while pending and len(in_flight) < limit:
                r = pending.pop(0)
                ref = task.remote(policy_ref, policy_name, spec, r, remote_dtpipe or str(dtpipe))
                in_flight[ref] = r
                submitted_at[r] = time.monotonic()
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            ref = ready[0]
            r = in_flight.pop(ref)
            try:
                out = ray.get(ref)
            except Exception:
                for other in in_flight:
                    ray.cancel(other, force=True)
                raise
            done[r] = {**out, "seconds": time.monotonic() - submitted_at[r]}
            _log(f"shard {r[0]}:{r[1]} done on {out['node']} ({len(done)}/{len(ranges)}, "
                 f"{time.monotonic() - started:.0f} s)")
    finally:
        ray.shutdown()
    merge_reports(dtpipe, [done[r]["report"] for r in ranges], policy, report, overwrite)
    return [{"range": list(r), "node": done[r]["node"], "seconds": done[r]["seconds"]} for r in ranges]


def _default_dtpipe():
    return os.environ.get("DTPIPE_BIN") or shutil.which("dtpipe") or "dtpipe"


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m dtpipe_sim.ray_eval",
        description="One dtpipe evaluation split into episode shards, each a Ray task running "
        "`dtpipe eval --episodes-range`, merged into one report with `dtpipe eval --merge`.",
    )
    p.add_argument("--address", required=True,
                   help="the Ray cluster: HEAD_IP:PORT of `ray start --head`, or `auto`")
    agent = p.add_mutually_exclusive_group(required=True)
    agent.add_argument("--policy", help="the ONNX policy from `dtpipe export-onnx`")
    agent.add_argument("--scripted", metavar="TASK:SKILL",
                       help="the scripted collection controllers instead, e.g. lift:mh-worse "
                       "(the env's reference score)")
    p.add_argument("--episodes", type=int, default=50, help="episodes of the whole evaluation")
    p.add_argument("--shard-size", type=int, default=25,
                   help="episodes per shard (each shard pays its workers' start-up once)")
    p.add_argument("--workers-per-shard", type=int, default=2,
                   help="env workers of one shard's `dtpipe eval`; also the CPUs Ray reserves for it")
    p.add_argument("--max-in-flight", type=int, default=None,
                   help="most shards running at once [default: as many as the cluster's CPUs allow]")
    p.add_argument("--shard-retries", type=int, default=3,
                   help="re-runs of a shard whose worker, node or dtpipe eval process dies")
    p.add_argument("--report", required=True, help="the merged JSON report (schemas/eval-report.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report")
    p.add_argument("--dtpipe", default=_default_dtpipe(),
                   help="the dtpipe binary on this host [default: $DTPIPE_BIN, else dtpipe on PATH]")
    p.add_argument("--remote-dtpipe", default=None,
                   help="the dtpipe binary's path on the nodes [default: --dtpipe]")
    p.add_argument("--mode", action="store_true", help="take the mode instead of sampling")
    for name in PASSTHROUGH_FLAGS:
        p.add_argument("--" + name.replace("_", "-"), default=None,
                       help="passed to every shard's dtpipe eval (see `dtpipe eval --help`)")
    args = p.parse_args(argv)
    scripted = None
    if args.scripted is not None:
        task, _, skill = args.scripted.partition(":")
        scripted = (task, skill or "ph")
    spec = EvalSpec(
        episodes=args.episodes,
        workers=args.workers_per_shard,
        mode=args.mode,
        scripted=scripted,
        flags={name: getattr(args, name) for name in PASSTHROUGH_FLAGS},
    )
    try:
        shards = evaluate(
            args.address, args.dtpipe, args.policy, spec, args.shard_size, args.report,
            overwrite=args.overwrite, shard_retries=args.shard_retries,
            max_in_flight=args.max_in_flight, remote_dtpipe=args.remote_dtpipe,
        )
    except KeyboardInterrupt:
        _log("interrupted: no report written")
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, subprocess.CalledProcessError) as exc:
        _log(f"error: {exc}")
        return 1
    except Exception as exc:  # a shard's failure arrives wrapped by Ray
        cause = getattr(exc, "cause", None) or exc
        _log(f"error: {cause}")
        return 1
    nodes = sorted({s["node"].split(" ")[0] for s in shards})
    _log(f"{len(shards)} shards on {len(nodes)} node(s): report in {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
