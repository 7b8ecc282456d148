"""Message fuzzing for the runtime: raw bytes and hostile well-formed messages.

Used by tests/test_fuzz.py (hundreds of messages) and `bench/reliability.py fuzz`
(10,000+). Calls go through a generic gRPC channel with identity
serializers, so the runtime's own parser sees exactly the bytes generated.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import grpc
from hypothesis import strategies as st

from minions.config import WorkloadConfig
from minions.v1 import function_pb2 as pb

METHODS = ("Sample", "Learn", "Check")
"""Methods fuzzed with raw bytes (Shutdown is excluded: any valid request stops the runtime,
which is its job)."""

PATHS = {"Sample": "/minions.v1.Function/Sample", "Learn": "/minions.v1.Function/Learn",
         "Check": "/grpc.health.v1.Health/Check"}


def _identity(b: bytes) -> bytes:
    return b


def raw_call(channel: grpc.Channel, method: str, body: bytes | Sequence[bytes],
             metadata: tuple[tuple[str, str], ...], timeout_s: float = 30.0) -> grpc.StatusCode:
    """Send `body` (one message, or a stream of them for Learn) as is; return the status.

    gRPC answers a body that does not parse as the method's message with
    INTERNAL "Exception deserializing request!" before the runtime sees it;
    that is reported as INVALID_ARGUMENT here, so INTERNAL or UNKNOWN always
    means the runtime's own code failed.
    """
    path = PATHS[method]
    try:
        if method == "Sample":
            call = channel.unary_stream(path, request_serializer=_identity,
                                        response_deserializer=_identity)
            assert isinstance(body, bytes)
            for _ in call(body, timeout=timeout_s, metadata=metadata):
                pass
        elif method == "Learn":
            stream = channel.stream_unary(path, request_serializer=_identity,
                                          response_deserializer=_identity)
            parts = [body] if isinstance(body, bytes) else list(body)
            stream(iter(parts), timeout=timeout_s, metadata=metadata)
        else:
            unary = channel.unary_unary(path, request_serializer=_identity,
                                        response_deserializer=_identity)
            unary(body, timeout=timeout_s, metadata=metadata)
    except grpc.RpcError as exc:
        if exc.code() == grpc.StatusCode.INTERNAL and \
                exc.details() == "Exception deserializing request!":
            return grpc.StatusCode.INVALID_ARGUMENT
        return exc.code()
    return grpc.StatusCode.OK


_SMALL_WORKLOAD = WorkloadConfig(hidden_sizes=(8,), num_envs=2, steps_per_env=8).to_json()

_CARRYING_WORKLOAD = WorkloadConfig(hidden_sizes=(8,), num_envs=2, steps_per_env=8,
                                    continue_episodes=True).to_json()

_workload_json = st.one_of(
    st.just(_SMALL_WORKLOAD),
    st.just(_CARRYING_WORKLOAD),
    st.text(max_size=64),
    st.dictionaries(st.sampled_from(["env_id", "num_envs", "hidden_sizes", "gamma", "x"]),
                    st.one_of(st.integers(-2**40, 2**40), st.text(max_size=8),
                              st.lists(st.integers(-5, 10**9), max_size=4), st.floats()),
                    max_size=4).map(json.dumps),
)

_array_chunks = st.builds(
    pb.ArrayChunk,
    name=st.one_of(st.sampled_from(["w/pi.0.weight", "batch/obs", "opt/step", "w/", "",
                                    "0/obs", "1/classic.state", "0/time_limit.elapsed", "9/"]),
                   st.text(max_size=12)),
    dtype=st.one_of(st.sampled_from(["<f4", "|u1", "<f8", "<i8", "|b1", "O", "<U4", "V8",
                                     ">f4", "xx", ""]), st.text(max_size=6)),
    shape=st.lists(st.integers(-5, 2**40), max_size=10),
    offset=st.integers(0, 2**64 - 1),
    data=st.binary(max_size=2048),
    compression=st.integers(0, 3),
    raw_size=st.one_of(st.integers(0, 4096), st.integers(0, 2**64 - 1)),
)

_state_refs = st.builds(pb.StateRef, hash=st.text(max_size=70), cached=st.booleans())


def sample_requests() -> st.SearchStrategy[bytes]:
    """Serialized SampleRequests with hostile field values."""
    return st.builds(
        pb.SampleRequest, workload_json=_workload_json, weights=_state_refs,
        weight_arrays=st.lists(_array_chunks, max_size=4),
        seed=st.integers(0, 2**64 - 1), num_envs=st.integers(0, 2**32 - 1),
        steps_per_env=st.integers(0, 2**32 - 1),
        env_state=st.lists(_array_chunks, max_size=4),
    ).map(lambda m: m.SerializeToString())


def learn_chunks() -> st.SearchStrategy[list[bytes]]:
    """Serialized Learn streams: a header or not, then hostile array chunks."""
    header = st.builds(
        pb.LearnHeader, workload_json=_workload_json, state=_state_refs,
        kl_coef=st.floats(allow_nan=True, allow_infinity=True), seed=st.integers(0, 2**64 - 1),
    ).map(lambda h: pb.LearnChunk(header=h))
    arrays = _array_chunks.map(lambda a: pb.LearnChunk(array=a))
    return st.tuples(st.lists(header, max_size=2), st.lists(arrays, max_size=5)).map(
        lambda parts: [m.SerializeToString() for m in parts[0] + parts[1]])
