"""How many CPUs a learner really has free, so its torch threads fit them.

A cloud function has its vCPUs to itself. A local one shares the machine,
and a torch op split over more threads than there are free cores waits at
every barrier for the thread that is not running: on this 2-core machine the
default CartPole update took 0.42 s on 2 threads and 0.45 s on 1, and 1.43 s
on 2 threads with one core kept busy by another process (1 thread: 0.41 s).
OMP_WAIT_POLICY=PASSIVE cuts that loss (0.59 s) but makes the quiet update
0.66 s, so the fix is the thread count, not the waiting (`bench/learner.py
threads`, medians of 3).

`CpuShare` measures, over a window of a learn call, how much CPU time
other processes took on this process's allowed CPUs (/proc/stat's busy
ticks less this process's own), and `FittedThreads` runs the next stretch
on the CPUs that were free, at least one and at most the function's vCPUs.
The windows are the call's own epochs, not the time before it: just before
a learn call the run's own actors were sampling on every core, and that is
not contention the update meets. A window per epoch, not per call, matters
when the contention starts inside a call: a Hopper update of 2 x 64 nets
took 17.2 s instead of 1.0 s when another process started in the middle
of it on 2 threads (bench/README.md). The first call has no window yet,
so it probes for PROBE_S first. A busy core beside a run then costs a
learner one thread, in proportion, rather than a stall at every barrier.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from types import TracebackType

log = logging.getLogger("minions.runtime.cpus")

PROBE_S = 0.05
BUSY_FIELDS = (0, 1, 2, 5, 6, 7)
"""user, nice, system, irq, softirq, steal of a /proc/stat cpu line (idle, iowait: free)."""
TICKS = os.sysconf("SC_CLK_TCK")


def busy_ticks(cpus: set[int]) -> int | None:
    """Busy clock ticks of `cpus` since boot, or None where /proc/stat cannot be read."""
    try:
        with open("/proc/stat") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    total = 0
    for line in lines:
        name, _, rest = line.partition(" ")
        if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus:
            values = rest.split()
            total += sum(int(values[i]) for i in BUSY_FIELDS if i < len(values))
    return total


def own_ticks() -> float:
    """This process's user and system time (all its threads), in clock ticks."""
    times = os.times()
    return (times.user + times.system) * TICKS


class CpuShare:
    """The CPUs other processes left free during the last measured window."""

    def __init__(self) -> None:
        self.cpus = os.sched_getaffinity(0)
        self.others: float | None = None
        """CPUs' worth of time others used in the last window (None: none measured)."""
        self._start: tuple[float, int, float] | None = None

    def begin(self) -> None:
        busy = busy_ticks(self.cpus)
        self._start = None if busy is None else (time.monotonic(), busy, own_ticks())

    def end(self) -> None:
        """Close the window `begin` opened: set `others` from it."""
        start, self._start = self._start, None
        busy = busy_ticks(self.cpus)
        if start is None or busy is None:
            return
        seconds = time.monotonic() - start[0]
        if seconds < 0.02:  # too short for clock ticks to say anything
            return
        others = ((busy - start[1]) - (own_ticks() - start[2])) / TICKS / seconds
        self.others = min(float(len(self.cpus)), max(0.0, others))

    def threads(self, limit: int) -> int:
        """`limit` (the function's vCPUs) cut to the CPUs free in the last window, rounded,
        at least 1; the first time, after probing PROBE_S."""
        if self.others is None:
            self.begin()
            time.sleep(PROBE_S)
            self.end()
        free = len(self.cpus) - (self.others or 0.0)
        return max(1, min(limit, math.floor(free + 0.5)))


class FittedThreads:
    """A learn call's torch threads, fitted to the free CPUs at its start and again at
    every `refit` (between epochs), each time from the window since the last fit.

        with fitted:                       # fit, then measure
            update(between_epochs=fitted.refit)
    """

    def __init__(self, share: CpuShare, limit: int, set_threads: Callable[[int], None],
                 get_threads: Callable[[], int]) -> None:
        self.share = share
        self.limit = limit
        self._set = set_threads
        self._get = get_threads

    def fit(self) -> int:
        threads = self.share.threads(self.limit)
        if threads != self._get():
            log.info("learning on %d thread(s): %.1f of %d CPUs were busy with other "
                     "processes", threads, self.share.others or 0.0, len(self.share.cpus))
            self._set(threads)
        return threads

    def refit(self) -> None:
        """Close the window, fit the threads to what it saw, open the next one."""
        self.share.end()
        self.fit()
        self.share.begin()

    def __enter__(self) -> FittedThreads:
        self.fit()
        self.share.begin()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.share.end()
