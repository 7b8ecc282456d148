"""The core's side of a placement: from a backend's Handles to instances that serve.

A backend only places, observes, stops and finds (minions.backend). Here
the core waits for what it placed: it polls `observe` (batched, at the
backend's `observe_interval_s`) until the platform runs the instance and
knows its address, then health-checks that address with the run's token
and TLS (`minions.client.wait_serving`), reporting a death at once with
the platform's reason. One deadline covers both.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from minions.backend import Backend, Handle, InstanceState, Observation
from minions.client import wait_serving
from minions.errors import LaunchError

GONE = (InstanceState.STOPPED, InstanceState.FAILED)
FIRST_POLL_S = 0.01
"""The first observe comes this soon; later ones back off to the backend's interval."""


@dataclass(frozen=True)
class Ready:
    """A placed instance whose runtime answered its health check."""

    handle: Handle
    address: str
    ready_seconds: float
    """From the start of the wait to the health check's answer."""

    @property
    def instance_id(self) -> str:
        return self.handle.instance_id


@dataclass(frozen=True)
class Credentials:
    """What the core proves and checks at an instance's address."""

    token: str
    tls_cert: bytes | None = None


def why_gone(handle: Handle, seen: Observation) -> str:
    return (f"{handle.role} instance {handle.instance_id} {seen.state}: "
            f"{seen.reason or 'the platform gave no reason'}")


def observe_one(backend: Backend, handle: Handle) -> Observation:
    [seen] = backend.observe([handle])
    return seen


def wait_addresses(backend: Backend, handles: Sequence[Handle], timeout_s: float
                   ) -> dict[str, Observation | LaunchError]:
    """Poll `observe` for all `handles` in one batch until each runs with an address,
    is gone, or the deadline passes; by instance id, its Observation or its error."""
    deadline = time.monotonic() + timeout_s
    waiting = {h.instance_id: h for h in handles}
    out: dict[str, Observation | LaunchError] = {}
    last: dict[str, Observation] = {}
    delay = FIRST_POLL_S
    while waiting:
        batch = list(waiting.values())
        for handle, seen in zip(batch, backend.observe(batch), strict=True):
            last[handle.instance_id] = seen
            if seen.state in GONE:
                out[handle.instance_id] = LaunchError(why_gone(handle, seen))
            elif seen.state is InstanceState.RUNNING and seen.address:
                out[handle.instance_id] = seen
            else:
                continue
            del waiting[handle.instance_id]
        if waiting and time.monotonic() >= deadline:
            for iid, handle in waiting.items():
                seen = last[iid]
                now = f"; it is {seen.state}" + (f": {seen.reason}" if seen.reason else "")
                out[iid] = LaunchError(f"{handle.role} instance {iid} was not running with an "
                                       f"address after {timeout_s:g} s{now}")
            break
        if waiting:
            time.sleep(min(delay, max(0.0, deadline - time.monotonic())))
            delay = min(backend.observe_interval_s, delay * 2)
    return out


def wait_ready(backend: Backend, handles: Sequence[Handle], timeout_s: float,
               credentials: Credentials) -> list[Ready | LaunchError]:
    """Each handle's Ready instance, or the LaunchError that says why it is not, in order."""
    start = time.monotonic()
    deadline = start + timeout_s
    seen = wait_addresses(backend, handles, timeout_s)

    def serving(handle: Handle) -> Ready | LaunchError:
        found = seen[handle.instance_id]
        if isinstance(found, LaunchError):
            return found
        assert found.address is not None
        last_check = 0.0

        def alive() -> str | None:
            nonlocal last_check
            now = time.monotonic()
            if now - last_check < backend.observe_interval_s:
                return None
            last_check = now
            now_seen = observe_one(backend, handle)
            return why_gone(handle, now_seen) if now_seen.state in GONE else None

        try:
            wait_serving(found.address, credentials.token,
                         max(0.1, deadline - time.monotonic()), alive=alive,
                         tls_cert=credentials.tls_cert)
        except LaunchError as exc:
            return exc
        return Ready(handle, found.address, time.monotonic() - start)

    if len(handles) == 1:
        return [serving(handles[0])]
    with ThreadPoolExecutor(max_workers=min(32, len(handles))) as pool:
        return list(pool.map(serving, handles))
