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


PROTOCOL_VERSION = 2


def decode_response(payload: bytes):
    """A response payload -> the response object, its binary float arrays put back in place as
    lists (`state`, `obs` -> {key: [...]}, ...), as a protocol-1 JSON response held them."""
    end = payload.find(b"\0")
    if end < 0:
        return json.loads(payload.decode("utf-8"))
    response = json.loads(payload[:end].decode("utf-8"))
    binary = payload[end + 1 :]
    layout = response.pop("f64")
    total = sum(count for _, count in layout)
    if len(binary) != 8 * total:
        raise ValueError(f"binary section of {len(binary)} bytes; 'f64' lists {total} values")
    values = struct.unpack(f"<{total}d", binary)
    offset = 0
    for name, count in layout:
        array = list(values[offset : offset + count])
        offset += count
        if name.startswith("obs/"):
            response.setdefault("obs", {})[name[len("obs/") :]] = array
        else:
            response[name] = array
    return response


class WorkerClient:
    def __init__(self, python=None, env=None, declare=True):
        """Starts a worker; `declare` sends the ping that declares this client's protocol, which
        the worker needs before any op but `ping` and `close`."""
        child_env = dict(os.environ if env is None else env)
        child_env.setdefault("MUJOCO_GL", "disable")
        self.proc = subprocess.Popen(
            [python or sys.executable, "-m", "dtpipe_sim.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL if child_env.get("DTPIPE_SIM_QUIET") else None,
            env=child_env,
        )
        if declare:
            reply = self.request("ping", protocol=PROTOCOL_VERSION)
            if reply != {"ok": True, "protocol": PROTOCOL_VERSION}:
                self.close()
                raise WorkerError(f"the worker refused protocol {PROTOCOL_VERSION}: {reply}")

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
        return decode_response(payload)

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
