"""Tests that measure the machine run alone, also when the suite runs in parallel.

`make test` runs the suite on pytest-xdist workers. A test marked `alone`
measures something of the whole machine (which CPUs other processes keep busy,
how far a round gets on a budget counted in vCPU-seconds), so another worker's
test would read as load to it. Every test takes one lock, shared by the
workers of a session: a test marked `alone` takes it exclusively and so runs
while no other test does; the others take it shared and run side by side.
"""

from __future__ import annotations

import fcntl
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True)
def machine_lock(request: pytest.FixtureRequest,
                 tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # a worker's base temp is SESSION/popen-gwN: the session folder is the workers' common one
    shared = tmp_path_factory.getbasetemp().parent
    alone = request.node.get_closest_marker("alone") is not None
    with open(shared / "machine.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        yield
