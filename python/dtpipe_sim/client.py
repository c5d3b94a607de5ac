"""A minimal Python client for the worker protocol (tests and controller measurements).

dtpipe's own client is in Rust; this one exists so the Python side can be exercised the
same way, through a subprocess and framed messages.
"""

import json
import os
import struct
import subprocess
import sys


class WorkerError(RuntimeError):
    """The worker answered ok:false."""


class WorkerClient:
    def __init__(self, python=None, env=None):
        child_env = dict(os.environ if env is None else env)
        child_env.setdefault("MUJOCO_GL", "disable")
        self.proc = subprocess.Popen(
            [python or sys.executable, "-m", "dtpipe_sim.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL if child_env.get("DTPIPE_SIM_QUIET") else None,
            env=child_env,
        )

    def send_raw(self, payload: bytes):
        self.proc.stdin.write(struct.pack("<I", len(payload)) + payload)
        self.proc.stdin.flush()

    def read_response(self):
        header = self.proc.stdout.read(4)
        if len(header) < 4:
            raise EOFError(f"worker closed stdout (exit code {self.proc.poll()})")
        (length,) = struct.unpack("<I", header)
        payload = self.proc.stdout.read(length)
        if len(payload) < length:
            raise EOFError("worker closed stdout inside a frame")
        return json.loads(payload.decode("utf-8"))

    def request(self, op, **fields):
        """Sends one request and returns the raw response object (ok true or false)."""
        self.send_raw(json.dumps({"op": op, **fields}).encode("utf-8"))
        return self.read_response()

    def call(self, op, **fields):
        """Like request, but raises WorkerError on ok:false."""
        response = self.request(op, **fields)
        if not response.get("ok"):
            raise WorkerError(f"{op}: {response.get('error')}")
        return response

    def close(self, timeout=10):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
