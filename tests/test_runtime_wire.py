"""The runtime's gRPC surface, for real: token checks, limits, malformed input."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from minions import serde
from minions.client import FunctionClient, channel_options
from minions.config import WorkloadConfig
from minions.placement import Ready
from minions.protocol import LearnTask, SampleTask
from minions.serde import content_hash, state_hash
from minions.v1 import function_pb2 as pb
from minions.v1 import function_pb2_grpc as pb_grpc
from minions.workload.envs import describe
from minions.workload.policy import ActorCritic
from minions.workload.ppo import make_optimizer
from minions.workload.state import optimizer_to_arrays, weights_to_arrays

CFG = WorkloadConfig(hidden_sizes=(8,), num_envs=2, steps_per_env=16, epochs=1,
                     minibatch_size=16)


@pytest.fixture
def stub(runtime: Ready) -> Iterator[pb_grpc.FunctionStub]:
    assert runtime.address
    with grpc.insecure_channel(runtime.address, options=channel_options()) as channel:
        yield pb_grpc.FunctionStub(channel)


def auth(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


def weights() -> dict[str, np.ndarray]:
    return weights_to_arrays(ActorCritic(describe(CFG.env_id), CFG.hidden_sizes))


def sample_request() -> pb.SampleRequest:
    w = weights()
    return serde.sample_request_to_proto(SampleTask(CFG, content_hash(w), w, 3, 2, 16))


def still_serves(runtime: Ready, token: str) -> None:
    """A real Sample call succeeds: the runtime survived whatever came before."""
    assert runtime.address
    client = FunctionClient(runtime.instance_id, runtime.address, token, 30.0)
    w = weights()
    result = client.sample(SampleTask(CFG, content_hash(w), None, 1, 2, 16), w)
    client.close()
    assert result.stats.env_steps == 32


def code_of(call: object) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as info:
        result = call() if callable(call) else call
        if hasattr(result, "__iter__") and not isinstance(result, pb.LearnReply):
            list(result)
    return info.value.code()


@pytest.mark.parametrize("metadata", [(), auth("wrong-token-0123456789"),
                                      (("authorization", "contract-token-0123456789abcdef"),)],
                         ids=["none", "wrong", "no-bearer"])
def test_every_method_refuses_calls_without_the_token(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str, metadata: tuple) -> None:
    assert runtime.address
    with grpc.insecure_channel(runtime.address) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        calls = {
            "Health": lambda: health.Check(health_pb2.HealthCheckRequest(), metadata=metadata),
            "Sample": lambda: stub.Sample(sample_request(), metadata=metadata),
            "Learn": lambda: stub.Learn(iter([pb.LearnChunk()]), metadata=metadata),
            "Shutdown": lambda: stub.Shutdown(pb.ShutdownRequest(), metadata=metadata),
        }
        for name, call in calls.items():
            assert code_of(call) == grpc.StatusCode.UNAUTHENTICATED, name
    still_serves(runtime, token)


def test_oversized_message_is_refused_and_runtime_keeps_serving(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str) -> None:
    request = sample_request()
    request.weight_arrays.append(pb.ArrayChunk(name="pad", dtype="|u1", shape=[17 << 20],
                                               data=bytes(17 << 20)))
    assert code_of(lambda: stub.Sample(request, metadata=auth(token))) \
        == grpc.StatusCode.RESOURCE_EXHAUSTED
    still_serves(runtime, token)


def malformed_samples() -> dict[str, pb.SampleRequest]:
    cases = {}
    r = sample_request()
    r.workload_json = "{not json"
    cases["bad json"] = r
    r = sample_request()
    r.workload_json = '{"lr_typo": 1}'
    cases["unknown field"] = r
    r = sample_request()
    r.weight_arrays[0].dtype = "O"
    cases["object dtype"] = r
    r = sample_request()
    r.weight_arrays[0].offset = 7
    cases["bad offset"] = r
    r = sample_request()
    r.weight_arrays[0].data += b"xx"
    cases["too many bytes"] = r
    r = sample_request()
    r.weight_arrays[0].shape[:] = [1 << 40, 1 << 20]
    cases["huge shape"] = r
    r = sample_request()
    del r.weight_arrays[0]
    cases["missing weight"] = r
    r = sample_request()
    r.num_envs = 0
    cases["no envs"] = r
    r = sample_request()
    r.weights.cached = True
    r.weights.hash = "0" * 32
    cases["unknown cached hash"] = r
    return cases


@pytest.mark.parametrize("case", list(malformed_samples()))
def test_malformed_sample_is_refused_and_runtime_keeps_serving(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str, case: str) -> None:
    request = malformed_samples()[case]
    code = code_of(lambda: stub.Sample(request, metadata=auth(token)))
    assert code in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION), case
    still_serves(runtime, token)


def learn_chunks(batch_edit: object = None, header: bool = True) -> list[pb.LearnChunk]:
    model = ActorCritic(describe(CFG.env_id), CFG.hidden_sizes)
    w = weights_to_arrays(model)
    opt = optimizer_to_arrays(model, make_optimizer(model, CFG))
    batch = {
        "obs": np.zeros((16, 2, 4), np.float32), "actions": np.zeros((16, 2), np.int64),
        "logp": np.full((16, 2), -0.69, np.float32), "values": np.zeros((16, 2), np.float32),
        "rewards": np.ones((16, 2), np.float32), "bootstrap": np.zeros((16, 2), np.float32),
        "dones": np.zeros((16, 2), np.bool_),
        "last_values": np.zeros(2, np.float32),
    }
    if callable(batch_edit):
        batch_edit(batch)
    chunks = list(serde.learn_task_to_stream(LearnTask(CFG, state_hash(w, opt), w, opt, batch,
                                                       0.0, 1)))
    return chunks if header else chunks[1:]


def test_learn_round_trip_and_malformed_batches(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str) -> None:
    reply = stub.Learn(iter(learn_chunks()), metadata=auth(token))
    assert reply.stats.samples == 32 and reply.state.hash
    bad = {
        "no header": learn_chunks(header=False),
        "missing rewards": learn_chunks(lambda b: b.pop("rewards")),
        "wrong shape": learn_chunks(lambda b: b.update(values=np.zeros((3, 2), np.float32))),
        "wrong obs size": learn_chunks(lambda b: b.update(obs=np.zeros((16, 2, 5), np.float32))),
        "integer rewards": learn_chunks(lambda b: b.update(rewards=np.ones((16, 2), np.int64))),
        "two headers": learn_chunks() + learn_chunks()[:1],
    }
    for case, chunks in bad.items():
        code = code_of(lambda c=chunks: stub.Learn(iter(c), metadata=auth(token)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT, case
    still_serves(runtime, token)


def test_cached_weights_skip_the_resend(runtime: Ready, token: str) -> None:
    assert runtime.address
    client = FunctionClient(runtime.instance_id, runtime.address, token, 30.0)
    w = weights()
    task = SampleTask(CFG, content_hash(w), None, 5, 2, 16)
    first = client.sample(task, w)
    full_bytes = client.last.bytes_sent
    second = client.sample(SampleTask(CFG, content_hash(w), None, 5, 2, 16), w)
    client.close()
    weight_bytes = sum(a.nbytes for a in w.values())
    assert full_bytes > weight_bytes
    assert full_bytes - client.last.bytes_sent > 0.8 * weight_bytes  # the weights stayed home
    # same seed, same weights: the warm instance returns the same rollout
    for key in first.rollout:
        np.testing.assert_array_equal(first.rollout[key], second.rollout[key])


def test_client_resends_in_full_when_the_instance_lost_its_cache(
        runtime: Ready, token: str) -> None:
    assert runtime.address
    client = FunctionClient(runtime.instance_id, runtime.address, token, 30.0)
    w = weights()
    client.cached_hash = content_hash(w)     # believes the instance holds weights it never got
    result = client.sample(SampleTask(CFG, content_hash(w), None, 5, 2, 16), w)
    client.close()
    assert result.stats.env_steps == 32
    assert client.last.bytes_sent > sum(a.nbytes for a in w.values())   # the full resend
    assert client.cached_hash == content_hash(w)
