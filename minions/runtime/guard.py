"""What stands between the network and the functions: the token check and call bounds.

A function listens on a public address, so everything here assumes the
caller may be anyone.

- A call without exactly one valid `authorization` header is refused
  before the runtime reads anything from it. gRPC's sync server reads a
  unary request message in a worker thread before it calls the handler;
  a refusal handler of that kind let a client that sends headers and never
  a body hold a worker forever (four such calls blocked every call, sixteen
  made every call fail with RESOURCE_EXHAUSTED). The refusal is therefore
  always a request-streaming handler that never touches its iterator: it
  answers UNAUTHENTICATED as soon as the headers are in.
- Every accepted call is served as request-streaming too, so that reading
  its request happens under `CallWatch`: a server-side deadline per call
  (the driver's call timeout plus a margin, MINIONS_CALL_TIMEOUT_S) and an
  inactivity limit while the runtime waits for the next message of a
  client stream (MINIONS_STREAM_IDLE_S). A call past either is cancelled.
  The wire format of a unary request is one message on a stream, so
  clients see no difference.
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import grpc

from minions.errors import WireError
from minions.wire import TOKEN_HEADER

log = logging.getLogger("minions.runtime")

DEADLINE_MARGIN_S = 5.0
"""The server cuts a call this long after the driver's own deadline should have."""


class Activity:
    """When the last call ended and how many are running: the idle clock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.in_flight = 0
        self.last = time.monotonic()

    def begin(self) -> None:
        with self._lock:
            self.in_flight += 1
            self.last = time.monotonic()

    def end(self) -> None:
        with self._lock:
            self.in_flight -= 1
            self.last = time.monotonic()

    def idle_for(self) -> float:
        with self._lock:
            return 0.0 if self.in_flight else time.monotonic() - self.last


@dataclass(eq=False)
class _Watched:
    method: str
    context: grpc.ServicerContext
    deadline: float
    waiting_since: float | None = None
    """When the call began waiting for its client's next message; None while it computes."""
    cut: str = field(default="")


class CallWatch:
    """Cancels calls past their deadline, or idle too long inside their request stream."""

    def __init__(self, call_timeout_s: float, stream_idle_s: float, max_calls: int,
                 tick_s: float = 0.1) -> None:
        self.call_timeout_s = call_timeout_s + DEADLINE_MARGIN_S
        self.stream_idle_s = stream_idle_s
        self.max_calls = max_calls
        """Authenticated calls in flight at most; refused calls never count (gRPC's own
        maximum_concurrent_rpcs counts them, so a flood of them could crowd the driver out)."""
        self._tick_s = tick_s
        self._calls: set[_Watched] = set()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.cut_calls = 0
        """Calls cancelled by this watch (for tests and the log)."""
        threading.Thread(target=self._run, name="call-watch", daemon=True).start()

    def enter(self, method: str, context: grpc.ServicerContext) -> _Watched:
        """Watch a call from now on, or refuse it when `max_calls` are in flight."""
        call = _Watched(method, context, time.monotonic() + self.call_timeout_s)
        with self._lock:
            full = len(self._calls) >= self.max_calls
            if not full:
                self._calls.add(call)
        if full:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"{self.max_calls} calls are in flight already")
        return call

    def leave(self, call: _Watched) -> None:
        with self._lock:
            self._calls.discard(call)

    def stop(self) -> None:
        self._stopped.set()

    def _run(self) -> None:
        while not self._stopped.wait(self._tick_s):
            now = time.monotonic()
            with self._lock:
                overdue = [c for c in self._calls if self._overdue(c, now)]
                for call in overdue:
                    self._calls.discard(call)
            for call in overdue:
                self.cut_calls += 1
                log.warning("cancelled a %s call: %s", call.method, call.cut)
                call.context.cancel()

    def _overdue(self, call: _Watched, now: float) -> bool:
        if now > call.deadline:
            call.cut = f"over its {self.call_timeout_s:g} s server-side deadline"
        elif call.waiting_since is not None and now - call.waiting_since > self.stream_idle_s:
            call.cut = f"no request message for {self.stream_idle_s:g} s"
        return bool(call.cut)


class _WatchedRequests:
    """A request iterator whose waits for the client are visible to the CallWatch, and
    which parses each message itself: gRPC answers a message its deserializer cannot
    parse with INTERNAL, where a malformed request is the caller's INVALID_ARGUMENT."""

    def __init__(self, requests: Iterator[bytes], call: _Watched,
                 parse: Callable[[bytes], Any] | None) -> None:
        self._requests = requests
        self._call = call
        self._parse = parse

    def __iter__(self) -> Iterator[Any]:
        return self

    def __next__(self) -> Any:
        self._call.waiting_since = time.monotonic()
        try:
            raw = next(self._requests)
        finally:
            self._call.waiting_since = None
        if self._parse is None:
            return raw
        try:
            return self._parse(raw)
        except Exception:  # protobuf's DecodeError, or anything a parser raises on junk
            # raised, not aborted: a servicer reading a stream maps WireError to
            # INVALID_ARGUMENT itself (an abort inside its try would become INTERNAL)
            raise WireError(f"a {self._call.method} request message does not parse") from None


class TokenInterceptor(grpc.ServerInterceptor):
    """Refuse, with UNAUTHENTICATED, every call that does not carry exactly one valid token;
    serve the others as request-streaming calls under the CallWatch."""

    def __init__(self, token: str, activity: Activity, watch: CallWatch) -> None:
        self._expected = f"Bearer {token}".encode()
        self._activity = activity
        self._watch = watch

    def accept_only(self, token: str) -> None:
        """From now on accept `token` and no other (a generic runtime's run token replaces
        its boot token when it is configured)."""
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation: Callable[[Any], Any], details: Any) -> Any:
        handler = continuation(details)
        if handler is None:
            return None
        presented = [value for key, value in (details.invocation_metadata or ())
                     if key == TOKEN_HEADER]
        if len(presented) == 1 and hmac.compare_digest(_as_bytes(presented[0]), self._expected):
            return _guarded(handler, details.method, self._activity, self._watch)
        reason = ("more than one authorization header" if len(presented) > 1
                  else "missing or wrong run token")
        return _refusal(handler.response_streaming, reason)


def _as_bytes(value: str | bytes) -> bytes:
    return value.encode() if isinstance(value, str) else value


def _refusal(response_streaming: bool, reason: str) -> Any:
    """A handler that refuses at once: request-streaming, so gRPC never waits for a body."""
    def abort(_requests: Any, context: grpc.ServicerContext) -> None:
        context.abort(grpc.StatusCode.UNAUTHENTICATED, reason)

    if response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort)
    return grpc.stream_unary_rpc_method_handler(abort)


def _guarded(handler: Any, method: str, activity: Activity, watch: CallWatch) -> Any:
    """The handler served as request-streaming, watched, and counted on the idle clock."""
    if handler.request_streaming:
        inner = handler.stream_stream if handler.response_streaming else handler.stream_unary
    else:
        inner = handler.unary_stream if handler.response_streaming else handler.unary_unary
    unary_request = not handler.request_streaming
    parse = handler.request_deserializer

    def request_of(requests: Iterator[Any], context: grpc.ServicerContext) -> Any:
        if not unary_request:
            return requests
        try:
            return next(requests)
        except StopIteration:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the call ended before its request")
        except WireError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))

    if handler.response_streaming:
        def serve_stream(requests: Iterator[Any], context: grpc.ServicerContext
                         ) -> Iterator[Any]:
            call = watch.enter(method, context)
            activity.begin()
            try:
                requests = _WatchedRequests(requests, call, parse)
                yield from inner(request_of(requests, context), context)
            finally:
                watch.leave(call)
                activity.end()
        return grpc.stream_stream_rpc_method_handler(
            serve_stream, response_serializer=handler.response_serializer)

    def serve_unary(requests: Iterator[Any], context: grpc.ServicerContext) -> Any:
        call = watch.enter(method, context)
        activity.begin()
        try:
            return inner(request_of(_WatchedRequests(requests, call, parse), context), context)
        finally:
            watch.leave(call)
            activity.end()
    return grpc.stream_unary_rpc_method_handler(
        serve_unary, response_serializer=handler.response_serializer)
