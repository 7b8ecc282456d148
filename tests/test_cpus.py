"""The learner's torch threads fit the CPUs other processes leave free."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from minions.runtime.cpus import CpuShare, FittedThreads

SPIN = [sys.executable, "-c", "while True: pass"]

# the tests read which CPUs the machine's other processes keep busy: nothing else may run
pytestmark = pytest.mark.alone


@pytest.fixture
def spinner() -> Iterator[subprocess.Popen[bytes]]:
    """Another process keeping one core busy, as in the issue's measurement."""
    proc = subprocess.Popen(SPIN)
    time.sleep(0.3)
    yield proc
    proc.kill()
    proc.wait()


def _window(share: CpuShare, seconds: float, work: threading.Thread | None = None) -> float:
    share.begin()
    if work is not None:
        work.start()
    time.sleep(seconds)
    if work is not None:
        work.join()
    share.end()
    assert share.others is not None
    return share.others


def _settle(share: CpuShare, quiet: float = 0.3, within_s: float = 20.0) -> None:
    """Wait until a window sees the machine quiet. The lock keeps other tests away, but
    not the processes an earlier test left exiting: a 50 ms probe in CI once read one
    of those as a busy core (1 thread of 2)."""
    deadline = time.monotonic() + within_s
    while _window(share, 0.3) > quiet:
        assert time.monotonic() < deadline, (
            f"other processes kept {share.others:.2f} CPUs busy for {within_s:.0f} s: "
            "the test needs a quiet machine")


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to share one")
def test_a_busy_core_costs_the_learner_a_thread(spinner: subprocess.Popen[bytes]) -> None:
    share = CpuShare()
    busy = _window(share, 0.6)
    assert busy >= 0.7, busy  # the spinner's core
    assert share.threads(len(share.cpus)) == len(share.cpus) - 1
    assert share.threads(1) == 1  # never more than the function's vCPUs, never fewer than 1
    spinner.kill()
    spinner.wait()
    quiet = _window(share, 0.6)
    assert quiet <= busy - 0.6, (quiet, busy)


def test_the_functions_own_work_is_not_contention() -> None:
    """Its own threads are what it is measuring for: they must not count as others'."""
    share = CpuShare()
    _settle(share)
    baseline = _window(share, 0.5)

    def spin() -> None:
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            pass

    own = _window(share, 0.5, threading.Thread(target=spin))
    assert own <= baseline + 0.3, (own, baseline)


def test_the_first_call_probes_before_it_has_a_window() -> None:
    share = CpuShare()
    started = time.monotonic()
    threads = share.threads(4)
    assert share.others is not None and 1 <= threads <= min(4, len(share.cpus))
    assert time.monotonic() - started < 0.5


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to share one")
def test_contention_that_starts_inside_a_call_is_met_at_the_next_epoch() -> None:
    """A window per epoch: a process that starts mid-update costs the update a thread
    from the next epoch on, not only from the next call."""
    threads = [0]
    share = CpuShare()
    limit = len(share.cpus)
    _settle(share)  # the fit on entering uses this quiet window, not a 50 ms probe
    fitted = FittedThreads(share, limit, lambda n: threads.__setitem__(0, n),
                           lambda: threads[0])
    with fitted:
        assert threads[0] == limit, share.others
        time.sleep(0.6)             # epoch 1, quiet
        fitted.refit()
        assert threads[0] == limit
        spinner = subprocess.Popen(SPIN)
        try:
            time.sleep(0.6)         # epoch 2: another process took a core
            fitted.refit()
            assert threads[0] == limit - 1, share.others
        finally:
            spinner.kill()
            spinner.wait()
        time.sleep(0.6)             # epoch 3: the core is free again
        fitted.refit()
        assert threads[0] == limit, share.others
