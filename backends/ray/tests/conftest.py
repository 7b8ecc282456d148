"""Ray test modules run one at a time on this machine.

`make test` runs the suite on several pytest-xdist workers. Each Ray module
starts Ray clusters of its own (an embedded one, a two-node cluster), and two at
once on one small machine would contend for Ray's ports, shared memory and
CPUs, so a module holds a lock, shared by the workers of a session, while it runs.
"""

from __future__ import annotations

import fcntl
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="module", autouse=True)
def one_ray_module_at_a_time(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # a worker's base temp is SESSION/popen-gwN: the session folder is the workers' common one
    shared = tmp_path_factory.getbasetemp().parent
    with open(shared / "ray-tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield
