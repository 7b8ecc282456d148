"""The ARM clients, their credential, retries of transient errors, create and delete pacing.

The SDK's own retry policy is turned off (`retry_total=0`): tenacity retries
here, only errors `errors.is_transient` names, waits what a 429's
Retry-After asks, and counts every retry so a run can report them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

from azure.core.credentials import AccessToken, TokenCredential
from tenacity import RetryCallState, Retrying, retry_if_exception, stop_after_attempt

from minions.errors import LaunchError
from minions_azure.config import AzureOptions
from minions_azure.errors import error_code, is_transient, retry_after_s

log = logging.getLogger("minions.azure")
T = TypeVar("T")
ARM_SCOPE = "https://management.azure.com/.default"

for _noisy in ("azure.core.pipeline.policies.http_logging_policy", "azure.identity"):
    logging.getLogger(_noisy).setLevel(logging.WARNING)


class StaticTokenCredential:
    """A fixed bearer token: for a local ARM emulator only (config refuses other endpoints)."""

    def __init__(self, token: str) -> None:
        self._token = token

    def get_token(self, *scopes: str, **kwargs: Any) -> AccessToken:
        return AccessToken(self._token, int(time.time()) + 3600)


def make_credential(options: AzureOptions) -> TokenCredential:
    if options.static_token:
        return StaticTokenCredential(options.static_token)
    from azure.identity import DefaultAzureCredential

    return DefaultAzureCredential()


def client_kwargs(options: AzureOptions) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"base_url": options.endpoint, "retry_total": 0,
                              "polling_interval": options.poll_interval_s}
    if options.ca_bundle:
        kwargs["connection_verify"] = options.ca_bundle
    return kwargs


class Retrier:
    """Runs ARM calls with tenacity, retrying transient errors only, and counts retries."""

    def __init__(self, options: AzureOptions) -> None:
        self.options = options
        self.retries = 0
        self._lock = threading.Lock()

    def _wait(self, state: RetryCallState) -> float:
        exc = state.outcome.exception() if state.outcome else None
        asked = retry_after_s(exc) if exc else None
        backoff = min(self.options.retry_max_wait_s, 0.5 * 2 ** (state.attempt_number - 1))
        return min(self.options.retry_max_wait_s, asked if asked is not None else backoff)

    def _before_sleep(self, what: str) -> Callable[[RetryCallState], None]:
        def note(state: RetryCallState) -> None:
            exc = state.outcome.exception() if state.outcome else None
            with self._lock:
                self.retries += 1
                total = self.retries
            wait = state.next_action.sleep if state.next_action else 0.0
            log.warning("%s: Azure answered %s; retry %d in %.1f s (%d ARM retries so far)",
                        what, error_code(exc) if exc else "?", state.attempt_number, wait, total)
        return note

    def call(self, what: str, fn: Callable[[], T]) -> T:
        retrying = Retrying(
            retry=retry_if_exception(is_transient),
            stop=stop_after_attempt(self.options.retry_attempts),
            wait=self._wait,
            before_sleep=self._before_sleep(what),
            reraise=True,
        )
        return retrying(fn)


ACI_LIMITS_DOC = ("https://learn.microsoft.com/en-us/azure/container-instances/"
                  "container-instances-resource-and-quota-limits")
"""ACI's "Resource and quota limits": container group creates per hour 300 and per 5
minutes 100; deletes per hour 300 and per 5 minutes 100 (per subscription and region)."""


class Pacer:
    """Keeps calls of one kind under every (calls, window) limit and spaced apart.

    Each window is a sliding one: a call waits until every window has room.
    A call that would wait longer than `max_wait_s` is refused with a
    LaunchError that says how long to wait (None: it always waits). The
    clock and the sleep are the pacer's own, so tests can pass fakes.
    """

    def __init__(self, windows: list[tuple[int, float]], spacing_s: float,
                 max_wait_s: float | None = 30.0, what: str = "container group creates",
                 fix: str = "", clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not windows or any(per < 1 or window <= 0 for per, window in windows):
            raise ValueError(f"windows must be (calls >= 1, seconds > 0) pairs: {windows}")
        self.windows = sorted(windows, key=lambda w: w[1])
        self.spacing_s = spacing_s
        self.max_wait_s = max_wait_s
        self.what = what
        self.fix = fix
        self._clock, self._sleep = clock, sleep
        self._times: deque[float] = deque()
        self._lock = threading.Lock()

    def _wait_s(self, now: float) -> tuple[float, tuple[int, float] | None]:
        """How long the next call must wait, and the window that makes it wait."""
        longest = self.windows[-1][1]
        while self._times and now - self._times[0] >= longest:
            self._times.popleft()
        wait, blocking = 0.0, None
        for per, window in self.windows:
            recent = [t for t in self._times if now - t < window]
            if len(recent) >= per:
                # the oldest of the last `per` calls must leave the window
                until = recent[-per] + window - now
                if until > wait:
                    wait, blocking = until, (per, window)
        if self._times:
            wait = max(wait, self._times[-1] + self.spacing_s - now)
        return wait, blocking

    def acquire(self) -> None:
        with self._lock:
            now = self._clock()
            wait, blocking = self._wait_s(now)
            if blocking is not None and self.max_wait_s is not None and wait > self.max_wait_s:
                per, window = blocking
                raise LaunchError(
                    f"{per} {self.what} in the last {window:g} s is the limit (ACI: "
                    f"{ACI_LIMITS_DOC}); the next is allowed in {wait:.0f} s. Fix: {self.fix}")
            if wait > 0:
                if blocking is not None:
                    log.info("pacing %s: waiting %.1f s for the %d-per-%g-s limit", self.what,
                             wait, *blocking)
                self._sleep(wait)
            self._times.append(self._clock())


class CreatePacer(Pacer):
    """Container group creates: at most `per_window` in `window_s` (and, when given,
    the other windows too), spaced `spacing_s` apart; a wait past `max_wait_s` is refused."""

    def __init__(self, per_window: int, window_s: float, spacing_s: float,
                 max_wait_s: float = 30.0, more_windows: tuple[tuple[int, float], ...] = (),
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__([(per_window, window_s), *more_windows], spacing_s, max_wait_s,
                         "container group creates",
                         "wait, reuse warm functions (--keep-warm), or raise "
                         "backend.azure.creates_per_hour / creates_per_5_minutes after a "
                         "limit increase", clock, sleep)


def create_pacer(options: AzureOptions, **fakes: Any) -> CreatePacer:
    """ACI's create limits: creates_per_hour in 3600 s and creates_per_5_minutes in 300 s."""
    return CreatePacer(options.creates_per_hour, 3600.0, options.create_spacing_s,
                       more_windows=((options.creates_per_5_minutes, 300.0),), **fakes)


def delete_pacer(options: AzureOptions, **fakes: Any) -> Pacer:
    """ACI's delete limits: deletes_per_hour in 3600 s and deletes_per_5_minutes in 300 s.
    A delete is never refused: it waits (a stop must delete everything)."""
    return Pacer([(options.deletes_per_hour, 3600.0), (options.deletes_per_5_minutes, 300.0)],
                 0.0, None, "container group deletes", "", **fakes)
