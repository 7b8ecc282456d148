"""DescribeTasks rounds: every concurrent `observe` of a cluster shares one.

The core observes from many threads at once (a placement's batch, and each
instance's liveness check while its health check runs). Each caller adds
its task ARNs to the next round and waits; one of them (the leader) makes
the round's calls, 100 ARNs a DescribeTasks, for the ARNs of every caller
that joined, and hands each its tasks. Rounds start at least `interval_s`
apart, so the calls do not grow with the number of tasks or threads; and a
round starts after every caller in it asked, so no caller gets a
description older than its question (a task it just stopped is stopped).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

DESCRIBE_LIMIT = 100
"""Tasks per DescribeTasks call."""

Describe = Callable[[list[str]], dict[str, dict[str, Any]]]
"""Describe at most DESCRIBE_LIMIT task ARNs: the tasks ECS knows, by ARN."""


def gone(task_arn: str) -> dict[str, Any]:
    """What a task ECS no longer knows looks like (it forgets stopped tasks after a while)."""
    return {"taskArn": task_arn, "lastStatus": "STOPPED", "desiredStatus": "STOPPED",
            "stoppedReason": "ECS no longer knows this task (MISSING)"}


def chunks(items: Sequence[str], size: int = DESCRIBE_LIMIT) -> Iterable[list[str]]:
    for start in range(0, len(items), size):
        yield list(items[start:start + size])


def describe_all(describe: Describe, arns: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Every ARN's task, 100 a call; a task ECS does not know is `gone`."""
    found: dict[str, dict[str, Any]] = {}
    for chunk in chunks(sorted(set(arns))):
        found.update(describe(chunk))
    return {arn: found.get(arn) or gone(arn) for arn in arns}


class _Round:
    def __init__(self) -> None:
        self.arns: set[str] = set()
        self.tasks: dict[str, dict[str, Any]] = {}
        self.error: BaseException | None = None
        self.done = False

    def result(self, arns: Sequence[str]) -> dict[str, dict[str, Any]]:
        if self.error is not None:
            raise self.error
        return {arn: self.tasks[arn] for arn in arns}


class DescribeRounds:
    """Coalesces concurrent describes of one cluster into rounds (thread-safe)."""

    def __init__(self, describe: Describe, interval_s: float) -> None:
        self._describe = describe
        self.interval_s = interval_s
        self._cond = threading.Condition()
        self._next: _Round | None = None
        """The round callers join now; detached by its leader when it starts."""
        self._leading = False
        self._last_start = -float("inf")
        self.rounds = 0
        """Rounds made so far (each is one DescribeTasks call per 100 ARNs)."""

    def describe(self, arns: Sequence[str]) -> dict[str, dict[str, Any]]:
        """The tasks of `arns` as described by a round that started after this call."""
        if not arns:
            return {}
        with self._cond:
            if self._next is None:
                self._next = _Round()
            mine = self._next
            mine.arns.update(arns)
            while not mine.done:
                if not self._leading:  # only a round not yet started has no leader
                    self._leading = True
                    break
                self._cond.wait()
            else:
                return mine.result(arns)
        try:
            pause = self._last_start + self.interval_s - time.monotonic()
            if pause > 0:
                time.sleep(pause)  # callers arriving meanwhile join this round
            with self._cond:
                assert self._next is mine, "only a leader detaches its round"
                self._next = None
                self._last_start = time.monotonic()
                self.rounds += 1
            mine.tasks = describe_all(self._describe, sorted(mine.arns))
        except BaseException as exc:
            mine.error = exc
        finally:
            with self._cond:
                if self._next is mine:  # it failed before it started: no one may join it
                    self._next = None
                mine.done = True
                self._leading = False
                self._cond.notify_all()
        return mine.result(arns)
