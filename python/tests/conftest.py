import os

import pytest

from dtpipe_sim.client import WorkerClient

os.environ.setdefault("MUJOCO_GL", "disable")


@pytest.fixture(scope="session")
def lift_worker():
    """One worker with Lift made, shared by the tests that only need a running env."""
    client = WorkerClient()
    made = client.call("make", task="lift")
    client.made = made
    yield client
    assert client.close() == 0


@pytest.fixture(scope="session")
def can_worker():
    client = WorkerClient()
    made = client.call("make", task="can")
    client.made = made
    yield client
    assert client.close() == 0
