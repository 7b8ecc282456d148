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


class ThreadChoice:
    """Which thread count, of those the free CPUs allow, runs this learner's epochs
    fastest: timed, not assumed.

    /proc/stat sees a process that is busy in bursts as a fraction of a core: one busy
    half of every 10 ms reads as 0.2 to 0.4 CPUs, so 2 of 2 CPUs count as free, and a
    2-thread update still waits at every barrier for the thread that is not running
    (`bench/learner.py small`, docs/design.md). On a quiet machine the two counts are
    about level for Hopper's 2 x 64 net, and a second thread pays for a larger one (a
    CNN). So once per `recheck` calls (and whenever the free CPUs allow a count it has
    not timed) a call times up to `TIMED_EPOCHS` epochs of each candidate, the cap and
    its halvings down to 1, in turn (2, 1, 2, 1: a burst of contention falls on both),
    and runs the rest of the call and the calls after it on the one whose epochs took
    least in all. The timed epochs are epochs 2
    and on, which lie between two `FittedThreads.refit`s (the first one also holds the
    update's preparation, the last its wrap-up), so 10 epochs time 2 each of 2 and 1,
    4 epochs 1 each, and 3 none. Epochs of one call are the same work, so they compare;
    a call whose free CPUs change while it times gives up and times again in the next.
    """

    TIMED_EPOCHS = 2

    def __init__(self, recheck: int = 25) -> None:
        self.recheck = recheck
        """Calls between timings (0: never time, run on every free CPU)."""
        self.best: dict[int, int] = {}
        """cap -> the fastest count timed under it."""
        self.timed: dict[int, float] = {}
        """Thread count -> seconds of its timed epochs, in the current or last timing."""
        self._age: dict[int, int] = {}
        self._plan: list[int] = []
        """The thread counts of the timed epochs still to run (empty: not timing)."""
        self._cap = 0

    @staticmethod
    def candidates(cap: int) -> list[int]:
        """cap, cap // 2, ... down to 1."""
        counts = [cap]
        while counts[-1] > 1:
            counts.append(counts[-1] // 2)
        return counts

    def start(self, cap: int, epochs: int) -> int:
        """A call of `epochs` epochs begins with `cap` threads free: the count its first
        epoch runs on. Its epochs 2 to epochs - 1 can be timed (the last one ends with
        the update's wrap-up): each candidate gets as many as fit, up to TIMED_EPOCHS,
        and a call with fewer than one each times nothing."""
        self._cap = cap
        age = self._age.get(cap, self.recheck)
        self._age[cap] = age + 1
        self._plan = []
        counts = self.candidates(cap)
        each = min(self.TIMED_EPOCHS, (epochs - 2) // len(counts))
        if self.recheck > 0 and cap > 1 and age >= self.recheck and each >= 1:
            self._plan = counts * each
            self.timed = dict.fromkeys(counts, 0.0)
        return self.best.get(cap, cap)

    def next(self, cap: int, ran: int, seconds: float | None) -> int:
        """An epoch ended that ran on `ran` threads for `seconds` (None: not a timed
        epoch); `cap` threads are free now. The count for the next epoch."""
        if cap != self._cap:  # the machine changed under the timing: not comparable, and
            self._cap, self._plan = cap, []  # still due in the next call
            return self.best.get(cap, cap)
        if not self._plan:
            return self.best.get(cap, cap)
        if seconds is not None and ran == self._plan[0] and ran in self.timed:
            self.timed[ran] += seconds
            self._plan.pop(0)
        if self._plan:
            return self._plan[0]
        best = min(self.timed, key=self.timed.__getitem__)
        log.info("learning on %d of %d free thread(s): their timed epochs took %s", best, cap,
                 ", ".join(f"{t:.3f} s on {n}" for n, t in sorted(self.timed.items())))
        self.best[cap], self._age[cap] = best, 0
        return best


class FittedThreads:
    """A learn call's torch threads, fitted to the free CPUs at its start and again at
    every `refit` (between epochs), each time from the window since the last fit, and
    among the counts those allow, the one `ThreadChoice` timed fastest.

        with fitted:                       # fit, then measure
            update(between_epochs=fitted.refit)
    """

    def __init__(self, share: CpuShare, limit: int, set_threads: Callable[[int], None],
                 get_threads: Callable[[], int], epochs: int,
                 choice: ThreadChoice | None = None) -> None:
        self.share = share
        self.limit = limit
        self.epochs = epochs
        self.choice = choice or ThreadChoice()
        self._set = set_threads
        self._get = get_threads
        self._epoch_started: float | None = None

    def _use(self, threads: int) -> None:
        if threads != self._get():
            log.info("learning on %d thread(s) of %d: %.1f of %d CPUs were busy with other "
                     "processes", threads, self.limit, self.share.others or 0.0,
                     len(self.share.cpus))
            self._set(threads)

    def refit(self) -> None:
        """Close the window, fit the threads to what it saw, open the next one."""
        now = time.monotonic()
        seconds = None if self._epoch_started is None else now - self._epoch_started
        self.share.end()
        ran = self._get()
        self._use(self.choice.next(self.share.threads(self.limit), ran, seconds))
        self.share.begin()
        self._epoch_started = time.monotonic()

    def __enter__(self) -> FittedThreads:
        self._use(self.choice.start(self.share.threads(self.limit), self.epochs))
        self._epoch_started = None  # the first epoch holds the update's preparation
        self.share.begin()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.share.end()
