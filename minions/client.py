"""The driver's side of the wire: one FunctionClient per running instance.

It attaches the run's token to every call, applies the call deadline, and
remembers which weights or learner state the instance already holds so the
next call can send a hash instead of the arrays.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from minions import serde, tls
from minions.errors import FunctionError, LaunchError, NonFiniteError, WireError
from minions.protocol import Arrays, LearnResult, LearnTask, SampleResult, SampleTask
from minions.v1 import function_pb2 as pb
from minions.v1 import function_pb2_grpc as pb_grpc
from minions.wire import MAX_BATCH_BYTES as MAX_RESULT_BYTES  # the driver's names for
from minions.wire import MAX_MESSAGE_BYTES as MAX_SEND_BYTES  # the runtime's limits
from minions.wire import SERVICE_NAME, TOKEN_HEADER
from minions.wire import channel_options as channel_options  # re-exported


class _Message(Protocol):
    def ByteSize(self) -> int: ...


M = TypeVar("M", bound=_Message)
R = TypeVar("R")


def open_channel(address: str, tls_cert: bytes | None = None) -> grpc.Channel:
    """A channel to one function: plaintext, or TLS trusting only the run's certificate.

    The certificate is the sole trust root and must be an end entity
    (`tls.pinned_root`): only then does BoringSSL accept it and nothing else.
    """
    if tls_cert is None:
        return grpc.insecure_channel(address, options=channel_options())
    credentials = grpc.ssl_channel_credentials(root_certificates=tls.pinned_root(tls_cert))
    options: list[tuple[str, Any]] = [*channel_options(),
                                      ("grpc.ssl_target_name_override", tls.SERVER_NAME)]
    return grpc.secure_channel(address, credentials, options=options)


def _metadata(token: str) -> tuple[tuple[str, str], ...]:
    return ((TOKEN_HEADER, f"Bearer {token}"),)


def wait_serving(address: str, token: str, timeout_s: float, alive: object = None,
                 tls_cert: bytes | None = None) -> float:
    """Poll the standard health service until SERVING; return seconds waited.

    `alive`, if given, is a callable returning an error string when the
    instance has died (so a crash is reported at once, not at the timeout).
    `tls_cert` is the run's pinned certificate when the functions serve TLS
    (`BackendContext.tls_cert`).
    """
    start = time.monotonic()
    deadline = start + timeout_s
    with open_channel(address, tls_cert) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        last_error = "no answer"
        while time.monotonic() < deadline:
            if callable(alive):
                dead = alive()
                if dead:
                    raise LaunchError(dead)
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME),
                                   timeout=min(1.0, max(0.05, deadline - time.monotonic())),
                                   metadata=_metadata(token))
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return time.monotonic() - start
                last_error = f"health status {reply.status}"
            except grpc.RpcError as exc:
                last_error = f"{exc.code().name}: {exc.details()}"
                if exc.code() == grpc.StatusCode.UNAUTHENTICATED:
                    raise LaunchError(f"{address} refused the run token ({last_error})") from exc
            time.sleep(0.02)
    raise LaunchError(
        f"{address} did not answer its health check in {timeout_s:g} s ({last_error})")


class _Counted(Generic[M]):
    """Passes messages through, adding up their serialized bytes."""

    def __init__(self, messages: Iterable[M]) -> None:
        self._messages = iter(messages)
        self.bytes = 0

    def __iter__(self) -> Iterator[M]:
        return self

    def __next__(self) -> M:
        message = next(self._messages)
        self.bytes += message.ByteSize()
        return message


@dataclass
class CallTiming:
    call_seconds: float = 0.0
    bytes_sent: int = 0
    bytes_received: int = 0


class FunctionClient:
    def __init__(self, instance_id: str, address: str, token: str, call_timeout_s: float,
                 tls_cert: bytes | None = None) -> None:
        self.instance_id = instance_id
        self.address = address
        self.call_timeout_s = call_timeout_s
        self._metadata = _metadata(token)
        self._channel = open_channel(address, tls_cert)
        self._stub = pb_grpc.FunctionStub(self._channel)
        self.cached_hash: str | None = None
        """The weights (actor) or state (learner) hash this instance holds."""
        self.last = CallTiming()
        self._in_flight: grpc.Future | None = None

    def cancel(self) -> None:
        """Cancel the Sample call in flight (a straggler past the round deadline)."""
        call = self._in_flight
        if call is not None:
            call.cancel()

    def _failed(self, method: str, exc: grpc.RpcError) -> FunctionError:
        return FunctionError(self.instance_id, method, f"{exc.code().name}: {exc.details()}")

    def _with_cache(self, method: str, state: str, call: Callable[[bool], R]) -> R:
        """Call with only the hash when the instance holds `state`; if it answers
        that it no longer does (FAILED_PRECONDITION), call again sending it in full."""
        cached = self.cached_hash == state
        try:
            return call(cached)
        except grpc.RpcError as exc:
            if not (cached and exc.code() == grpc.StatusCode.FAILED_PRECONDITION):
                raise self._failed(method, exc) from exc
        self.cached_hash = None
        try:
            return call(False)
        except grpc.RpcError as exc:
            raise self._failed(method, exc) from exc

    def sample(self, task: SampleTask, weights: Arrays) -> SampleResult:
        """Run Sample, sending `weights` only when the instance lacks them."""
        start = time.perf_counter()

        def call(cached: bool) -> tuple[SampleResult, int, int]:
            task.weights = None if cached else weights
            request = serde.sample_request_to_proto(task)
            if request.ByteSize() > MAX_SEND_BYTES:
                raise WireError(f"a Sample request of {request.ByteSize()} bytes (the policy "
                                f"weights and the envs' states) exceeds the {MAX_SEND_BYTES}-"
                                "byte message limit")
            call = self._stub.Sample(request, timeout=self.call_timeout_s,
                                     metadata=self._metadata)
            self._in_flight = call
            try:
                stream = _Counted(call)
                result = serde.sample_result_from_stream(stream, MAX_RESULT_BYTES)
            finally:
                self._in_flight = None
            return result, request.ByteSize(), stream.bytes

        result, sent, received = self._with_cache("Sample", task.weights_hash, call)
        self.cached_hash = task.weights_hash
        bad = serde.first_non_finite(result.rollout)
        if bad is not None:  # never batched for the learner: the run stops here
            raise NonFiniteError(self.instance_id, "Sample", f"a rollout ({bad!r})")
        self.last = CallTiming(time.perf_counter() - start, sent, received)
        return result

    def learn(self, task: LearnTask, weights: Arrays, optimizer: Arrays) -> LearnResult:
        """Run Learn, sending the state only when the instance lacks it."""
        start = time.perf_counter()

        def call(cached: bool) -> tuple[pb.LearnReply, int]:
            task.weights, task.optimizer = (None, None) if cached else (weights, optimizer)
            chunks = _Counted(serde.learn_task_to_stream(task))
            reply = self._stub.Learn(chunks, timeout=self.call_timeout_s,
                                     metadata=self._metadata)
            return reply, chunks.bytes

        reply, sent = self._with_cache("Learn", task.state_hash, call)
        result = serde.learn_reply_from_proto(reply, MAX_RESULT_BYTES)
        bad = serde.first_non_finite(result.weights) or serde.first_non_finite(result.optimizer)
        if bad is not None:  # never used, never checkpointed: the run stops here
            raise NonFiniteError(self.instance_id, "Learn", f"learner state ({bad!r})")
        self.cached_hash = result.state_hash
        self.last = CallTiming(time.perf_counter() - start, sent, reply.ByteSize())
        return result

    def shutdown(self, reason: str = "") -> None:
        try:
            self._stub.Shutdown(pb.ShutdownRequest(reason=reason), timeout=5.0,
                                metadata=self._metadata)
        except grpc.RpcError as exc:
            raise self._failed("Shutdown", exc) from exc

    def close(self) -> None:
        self._channel.close()


def configure(address: str, boot_token: str, variables: Mapping[str, str],
              tls_cert: bytes | None = None, timeout_s: float = 30.0) -> str:
    """Give a generic runtime (started with a boot token) its run: `variables` are the
    run's settings (`RuntimeSettings.to_env()` and `secrets()`); returns the role it
    now serves. After this only the run's token is accepted there."""
    request = pb.ConfigureRequest(settings_json=json.dumps(dict(variables)))
    with open_channel(address, tls_cert) as channel:
        try:
            reply = pb_grpc.FunctionStub(channel).Configure(
                request, timeout=timeout_s, metadata=_metadata(boot_token))
        except grpc.RpcError as exc:
            raise FunctionError(address, "Configure", f"{exc.code().name}: {exc.details()}") \
                from exc
    return str(reply.role)
