"""Tests that measure the machine run alone, also when the suite runs in parallel;
and no test leaves its worker with Ctrl-C ignored or blocked.

`make test` runs the suite on pytest-xdist workers. A test marked `alone`
measures something of the whole machine (which CPUs other processes keep busy,
how far a round gets on a budget counted in vCPU-seconds), so another worker's
test would read as load to it. Every test takes one lock, shared by the
workers of a session: a test marked `alone` takes it exclusively and so runs
while no other test does; the others take it shared and run side by side.
"""

from __future__ import annotations

import fcntl
import signal
import warnings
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


# A suite started in the background by a non-interactive shell (`make test &` in a
# script) inherits SIGINT ignored: POSIX shells ignore SIGINT and SIGQUIT in
# asynchronous commands when job control is off. Every deploy a test starts would
# inherit that too and never see the Ctrl-C the test sends (all four Ctrl-C tests
# failed so). The suite puts the default back for itself and its children.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
SIGINT_AT_START = signal.getsignal(signal.SIGINT)
MASK_AT_START = signal.pthread_sigmask(signal.SIG_BLOCK, [])


@pytest.fixture(autouse=True)
def sigint_as_at_start(request: pytest.FixtureRequest) -> Iterator[None]:
    """Put SIGINT's handler and the signal mask back as the worker started, after
    each test (before it too, against a wider fixture that changed them), so that
    no test leaves a later one's children with Ctrl-C ignored or blocked; a
    warning names the test that changed them.
    """
    for when in ("before", "after"):
        changed = []
        if signal.getsignal(signal.SIGINT) is not SIGINT_AT_START:
            changed.append(f"SIGINT's handler ({signal.getsignal(signal.SIGINT)!r})")
            signal.signal(signal.SIGINT, SIGINT_AT_START)
        if signal.pthread_sigmask(signal.SIG_BLOCK, []) != MASK_AT_START:
            changed.append("the signal mask")
            signal.pthread_sigmask(signal.SIG_SETMASK, MASK_AT_START)
        if changed:
            warnings.warn(f"{when} {request.node.nodeid}: {' and '.join(changed)} had "
                          "changed; put back as the worker started", stacklevel=1)
        if when == "before":
            yield
