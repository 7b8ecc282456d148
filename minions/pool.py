"""The warm pool: backend-agnostic reuse of running instances.

`acquire(role, n)` hands out warm instances first and launches the rest
concurrently (a partial failure terminates what did start). `release`
keeps instances warm by policy (none, or up to N per role for T seconds);
`prewarm(role, n)` starts instances in the background so their cold start
overlaps other work. Every second an instance lives, warm or busy, is in
the ledger.

`close()` must leave nothing running even while other threads still use
the pool (a Ctrl-C can land inside `ThreadPoolExecutor.submit`, so a
worker thread the caller never joins goes on sampling and, when its
instance is stopped under it, relaunches). So close marks the pool
closing, waits for the launches in flight to be registered, stops
everything, and from then on a launch raises PoolClosedError and a
release stops the instance instead of keeping it warm.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Protocol

from minions.backend import Backend, Handle, LaunchSpec
from minions.billing import Ledger
from minions.client import FunctionClient
from minions.errors import LaunchError, PoolClosedError
from minions.placement import Credentials, Ready, wait_ready

log = logging.getLogger("minions.pool")


@dataclass(frozen=True)
class WarmPolicy:
    keep: int = -1
    """Instances per role kept after release: -1 all, 0 none."""
    ttl_s: float = 60.0
    """Seconds a released instance stays warm before it is terminated."""


@dataclass
class Worker:
    """A ready instance and the client that calls it."""

    handle: Handle
    address: str
    client: FunctionClient
    warm_since: float | None = None
    ready_seconds: float = 0.0
    """How long this worker took to become ready (0 when it came warm)."""

    @property
    def instance_id(self) -> str:
        return self.handle.instance_id

    @property
    def role(self) -> str:
        return self.handle.role


class LaunchGate(Protocol):
    """What may refuse a launch before it is placed (the budget watchdog)."""

    def reserve(self, role: str, n: int) -> AbstractContextManager[None]: ...


@dataclass
class PoolStats:
    launched: int = 0
    warm_hits: int = 0
    expired: int = 0


@dataclass
class WarmPool:
    backend: Backend
    ledger: Ledger
    make_spec: Callable[[str], LaunchSpec]
    credentials: Credentials
    policy: WarmPolicy = field(default_factory=WarmPolicy)
    launch_timeout_s: float = 120.0
    call_timeout_s: float = 300.0
    stats: PoolStats = field(default_factory=PoolStats)
    gate: LaunchGate | None = None
    """Checked around every placement (until the ledger has the instances): the
    budget watchdog refuses launches it could not stop within the budget."""
    _warm: dict[str, list[Worker]] = field(default_factory=dict)
    _busy: dict[str, Worker] = field(default_factory=dict)
    _pending: dict[str, Handle] = field(default_factory=dict)
    """Launched, not yet ready: close() must reach these too."""
    _prewarming: dict[str, list[Future[None]]] = field(default_factory=dict)
    _background: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(max_workers=2, thread_name_prefix="prewarm"))
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _closing: bool = False
    _launches: int = 0
    """backend.launch calls in flight; close() waits for them to be registered."""
    _launched: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self._launched = threading.Condition(self._lock)

    def acquire(self, role: str, n: int) -> list[Worker]:
        """n ready workers of `role`: warm ones first, the rest launched concurrently.

        It does not reap: the caller decides when TTLs are enforced (the
        trainer does at the start of each round), so the warm set it checked
        its budget against is the one acquire hands out.
        """
        self._join_prewarm(role)
        with self._lock:
            warm = self._warm.setdefault(role, [])
            reused, self._warm[role] = warm[:n], warm[n:]
            for w in reused:
                w.warm_since = None
                w.ready_seconds = 0.0
                self._busy[w.instance_id] = w
            self.stats.warm_hits += len(reused)
        missing = n - len(reused)
        if missing == 0:
            return reused
        try:
            fresh = self._launch(role, missing)
        except BaseException:
            self.release(reused)
            raise
        return reused + fresh

    def prewarm(self, role: str, n: int = 1) -> None:
        """Start n instances of `role` now; they join the warm set when ready.

        A later acquire of the role waits for them. Nothing happens when the
        policy keeps nothing warm.
        """
        if self.policy.keep == 0 or self.policy.ttl_s <= 0:
            return
        future = self._background.submit(lambda: self.release(self._launch(role, n)))
        with self._lock:
            self._prewarming.setdefault(role, []).append(future)

    def _join_prewarm(self, role: str | None = None) -> None:
        with self._lock:
            roles = [role] if role is not None else list(self._prewarming)
            futures = [f for r in roles for f in self._prewarming.pop(r, [])]
        for future in futures:
            exc = future.exception()
            if exc is not None:
                log.warning("pre-warming failed (%s); launching on demand instead", exc)

    def _launch(self, role: str, n: int) -> list[Worker]:
        specs = [self.make_spec(role) for _ in range(n)]
        with self._lock:
            if self._closing:
                raise PoolClosedError(f"not launching {n} {role} instances: the run is ending")
            self._launches += 1
        try:
            with self.gate.reserve(role, n) if self.gate else contextlib.nullcontext():
                handles = self.backend.place(specs)
                with self._lock:
                    for handle in handles:
                        self.ledger.opened(handle)
                        self._pending[handle.instance_id] = handle
                    self.stats.launched += len(handles)
                    halted = self._closing
        finally:
            with self._lock:
                self._launches -= 1
                self._launched.notify_all()
        if halted:  # halted while placing: stop them now, not once they are ready
            with self._lock:
                for handle in handles:
                    self._pending.pop(handle.instance_id, None)
            self._stop_handles(handles)
            raise PoolClosedError(f"{n} {role} instances were placed as the run ended; "
                                  "they were stopped")
        results = wait_ready(self.backend, handles, self.launch_timeout_s, self.credentials)
        errors = [r for r in results if isinstance(r, LaunchError)]
        with self._lock:  # out of pending and into busy at once: close() sees it in one
            for handle in handles:
                self._pending.pop(handle.instance_id, None)
            closing = self._closing
            workers = [] if errors or closing else [self._worker(r) for r in results
                                                    if isinstance(r, Ready)]
            for w in workers:
                self._busy[w.instance_id] = w
        if errors or closing:
            self._stop_handles(handles)
            if closing:
                raise PoolClosedError(f"{n} {role} instances started as the run ended; "
                                      "they were stopped")
            raise LaunchError(f"{len(errors)} of {n} {role} instances failed to start: "
                              f"{errors[0]}") from errors[0]
        return workers

    def _worker(self, ready: Ready) -> Worker:
        self.ledger.ready(ready.instance_id)
        client = FunctionClient(ready.instance_id, ready.address, self.credentials.token,
                                self.call_timeout_s, self.credentials.tls_cert)
        return Worker(ready.handle, ready.address, client, ready_seconds=ready.ready_seconds)

    def release(self, workers: Sequence[Worker], healthy: bool = True) -> None:
        """Return workers: kept warm by the policy, terminated otherwise (or if not healthy)."""
        to_stop: list[Worker] = []
        now = time.monotonic()
        with self._lock:
            for w in workers:
                self._busy.pop(w.instance_id, None)
                warm = self._warm.setdefault(w.role, [])
                keep = self.policy.keep < 0 or len(warm) < self.policy.keep
                if healthy and keep and self.policy.ttl_s > 0 and not self._closing:
                    w.warm_since = now
                    warm.append(w)
                else:
                    to_stop.append(w)
        self._stop(to_stop)

    def trim(self, role: str, keep_n: int) -> int:
        """Terminate warm workers of `role` beyond `keep_n` (the newest stay); return how many."""
        with self._lock:
            warm = self._warm.get(role, [])
            surplus, self._warm[role] = warm[:max(0, len(warm) - keep_n)], \
                warm[max(0, len(warm) - keep_n):]
        self._stop(surplus)
        return len(surplus)

    def reap(self) -> None:
        """Terminate warm workers past their TTL."""
        now = time.monotonic()
        expired: list[Worker] = []
        with self._lock:
            for role, warm in self._warm.items():
                keep = [w for w in warm if now - (w.warm_since or now) < self.policy.ttl_s]
                expired += [w for w in warm if w not in keep]
                self._warm[role] = keep
            self.stats.expired += len(expired)
        self._stop(expired)

    def warm_count(self, role: str) -> int:
        with self._lock:
            return len(self._warm.get(role, []))

    def _stop(self, workers: Sequence[Worker]) -> None:
        if not workers:
            return
        for w in workers:
            w.client.close()
        self._stop_handles([w.handle for w in workers])

    def _stop_handles(self, handles: Sequence[Handle]) -> None:
        try:
            self.backend.stop(handles)
        finally:
            stopped = time.time()
            for handle in handles:
                if handle.instance_id in self.ledger.lives:
                    self.ledger.closed(handle.instance_id, stopped)

    def join_prewarm(self) -> None:
        """Wait for every pre-warm in flight (a failed one is logged, not raised)."""
        self._join_prewarm()

    def halt(self) -> int:
        """Stop everything now, from any thread, without waiting for launches in flight
        (those stop their instances as soon as they are placed): cancel the calls in
        flight, stop every warm, busy and starting instance and refuse launches.
        Returns how many instances it stopped."""
        with self._lock:
            self._closing = True
            busy = list(self._busy.values())
            workers = [w for ws in self._warm.values() for w in ws] + busy
            pending = list(self._pending.values())
            self._warm.clear()
        for w in busy:
            w.client.cancel()
        self._stop(workers)
        if pending:
            self._stop_handles(pending)
        return len(workers) + len(pending)

    def close(self) -> None:
        """Terminate every instance the pool holds, warm, busy or starting, and
        refuse launches from then on (see the module docstring)."""
        with self._lock:
            self._closing = True
        self._join_prewarm()
        self._background.shutdown(wait=True)
        with self._lock:
            while self._launches:  # a launch in flight registers its instances, then we stop them
                self._launched.wait()
            workers = [w for ws in self._warm.values() for w in ws] + list(self._busy.values())
            pending = list(self._pending.values())
            self._warm.clear()
            self._busy.clear()
            self._pending.clear()
        self._stop(workers)
        if pending:
            self._stop_handles(pending)
