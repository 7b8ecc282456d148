"""Outside-in probes of a real runtime, through stubs built from the .proto at test time.

The stubs are generated here (grpc_tools.protoc into a temporary folder, as the
`wireprobe` package, with their own descriptor pool), not taken from the
committed minions/v1: the probes speak the wire format the .proto defines,
and nothing of the runtime's own message code is on their side of the wire.
"""

from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import grpc
import numpy as np
import pytest
from google.protobuf.message import DecodeError
from grpc_health.v1 import health_pb2

from minions.config import WorkloadConfig
from minions.placement import Ready
from minions.serde import content_hash, state_hash
from minions.testing.backend_contract import contract_spec, start
from minions.workload.envs import describe
from minions.workload.policy import ActorCritic
from minions.workload.ppo import make_optimizer
from minions.workload.state import optimizer_to_arrays, weights_to_arrays
from minions_local import LocalBackend

REPO = Path(__file__).resolve().parents[1]
PROTO = REPO / "protos" / "minions" / "v1" / "function.proto"

SAMPLE = "/minions.v1.Function/Sample"
LEARN = "/minions.v1.Function/Learn"
SHUTDOWN = "/minions.v1.Function/Shutdown"
CONFIGURE = "/minions.v1.Function/Configure"
CHECK = "/grpc.health.v1.Health/Check"
WATCH = "/grpc.health.v1.Health/Watch"
METHODS = (SAMPLE, LEARN, SHUTDOWN, CONFIGURE, CHECK, WATCH)
SERVING = health_pb2.HealthCheckResponse(
    status=health_pb2.HealthCheckResponse.SERVING).SerializeToString()

CFG = WorkloadConfig(hidden_sizes=(8,), num_envs=2, steps_per_env=16, epochs=1,
                     minibatch_size=16)


@pytest.fixture(scope="module")
def wire(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """function_pb2 generated from the .proto now, importable as `wireprobe.function_pb2`."""
    from grpc_tools import protoc

    root = tmp_path_factory.mktemp("wireprobe")
    (root / "src" / "wireprobe").mkdir(parents=True)
    (root / "out" / "wireprobe").mkdir(parents=True)
    shutil.copy(PROTO, root / "src" / "wireprobe" / "function.proto")
    assert protoc.main(["protoc", f"-I{root / 'src'}", f"--python_out={root / 'out'}",
                        f"--grpc_python_out={root / 'out'}", "wireprobe/function.proto"]) == 0
    module = root / "out" / "wireprobe" / "function_pb2.py"
    source = module.read_text()
    # A pool of its own: the committed stubs already hold minions.v1.* in the default one.
    assert source.count("_descriptor_pool.Default()") == 1
    module.write_text(source.replace("_descriptor_pool.Default()",
                                     "_descriptor_pool.DescriptorPool()"))
    (root / "out" / "wireprobe" / "__init__.py").write_text("")
    sys.path.insert(0, str(root / "out"))
    try:
        pb = importlib.import_module("wireprobe.function_pb2")
        stubs = importlib.import_module("wireprobe.function_pb2_grpc")
        assert stubs.FunctionStub and pb.__file__.startswith(str(root))
        from minions.v1 import function_pb2 as committed
        assert pb.SampleRequest is not committed.SampleRequest
        yield pb
    finally:
        sys.path.remove(str(root / "out"))
        for name in [n for n in sys.modules if n == "wireprobe" or n.startswith("wireprobe.")]:
            del sys.modules[name]


# ----------------------------------------------------------------------------- helpers


def connect(address: str) -> grpc.Channel:
    """A channel with a connection of its own (gRPC shares one between equal channels by
    default): the probes' calls never ride on another probe's connection."""
    return grpc.insecure_channel(address, options=[("grpc.use_local_subchannel_pool", 1)])


def identity(data: bytes) -> bytes:
    return data


def bearer(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


def raw_call(channel: grpc.Channel, method: str, body: bytes, metadata: Any = (),
             timeout: float = 5.0) -> list[bytes]:
    """Call `method` with `body` as its raw request; the raw reply messages.

    Every method is called as stream-stream: on the wire a unary request is one
    message on a stream, and the reply stream ends with the call's status.
    """
    call = channel.stream_stream(method, request_serializer=identity,
                                 response_deserializer=identity)
    return list(call(iter([body]), metadata=metadata, timeout=timeout))


def status_of(thunk: Callable[[], object]) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        thunk()
    return info.value


def model_arrays() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    model = ActorCritic(describe(CFG.env_id), CFG.hidden_sizes)
    return weights_to_arrays(model), optimizer_to_arrays(model, make_optimizer(model, CFG))


def chunk(pb: ModuleType, name: str, array: np.ndarray) -> Any:
    array = np.ascontiguousarray(array)
    return pb.ArrayChunk(name=name, dtype=array.dtype.str, shape=list(array.shape), offset=0,
                         data=array.tobytes())


def sample_body(pb: ModuleType, num_envs: int = 1, steps: int = 32) -> bytes:
    weights, _ = model_arrays()
    return pb.SampleRequest(
        workload_json=CFG.to_json(), weights=pb.StateRef(hash=content_hash(weights)),
        weight_arrays=[chunk(pb, n, a) for n, a in weights.items()],
        seed=7, num_envs=num_envs, steps_per_env=steps).SerializeToString()


def learn_bodies(pb: ModuleType, kl_coef: float = 0.0,
                 actions: np.ndarray | None = None) -> list[bytes]:
    weights, optimizer = model_arrays()
    batch = {
        "obs": np.zeros((16, 2, 4), np.float32),
        "actions": np.zeros((16, 2), np.int64) if actions is None else actions,
        "logp": np.full((16, 2), -0.69, np.float32), "values": np.zeros((16, 2), np.float32),
        "rewards": np.ones((16, 2), np.float32), "bootstrap": np.zeros((16, 2), np.float32),
        "dones": np.zeros((16, 2), np.bool_), "last_values": np.zeros(2, np.float32),
    }
    header = pb.LearnHeader(workload_json=CFG.to_json(),
                            state=pb.StateRef(hash=state_hash(weights, optimizer)),
                            kl_coef=kl_coef, seed=1)
    arrays = {**{f"w/{n}": a for n, a in weights.items()},
              **{f"opt/{n}": a for n, a in optimizer.items()},
              **{f"batch/{n}": a for n, a in batch.items()}}
    return [pb.LearnChunk(header=header).SerializeToString(),
            *(pb.LearnChunk(array=chunk(pb, n, a)).SerializeToString()
              for n, a in arrays.items())]


def sample_works(pb: ModuleType, channel: grpc.Channel, token: str,
                 timeout: float = 30.0) -> None:
    """A real authenticated Sample on CartPole answers 32 env steps."""
    replies = [pb.SampleChunk.FromString(r)
               for r in raw_call(channel, SAMPLE, sample_body(pb), bearer(token), timeout)]
    assert replies[-1].HasField("stats") and replies[-1].stats.env_steps == 32
    [obs] = [r.array for r in replies if r.HasField("array") and r.array.name == "obs"]
    assert list(obs.shape) == [32, 1, 4]


def health_works(channel: grpc.Channel, token: str, timeout: float = 5.0) -> None:
    assert raw_call(channel, CHECK, b"", bearer(token), timeout) == [SERVING]


def valid_bodies(pb: ModuleType) -> dict[str, list[bytes]]:
    """A well-formed request for every method (for the token probes)."""
    return {SAMPLE: [sample_body(pb)], LEARN: learn_bodies(pb)[:1],
            SHUTDOWN: [pb.ShutdownRequest(reason="probe").SerializeToString()],
            CONFIGURE: [pb.ConfigureRequest(settings_json="{}").SerializeToString()],
            CHECK: [b""], WATCH: [b""]}


# ----------------------------------------------------------------------------- a. tokens


def test_every_method_refuses_every_near_miss_of_the_token(
        wire: ModuleType, runtime: Ready, token: str) -> None:
    assert runtime.address
    near_misses: dict[str, tuple[tuple[str, str], ...]] = {
        "missing": (),
        "wrong": bearer("wrong-token-0123456789abcdef"),
        "empty": (("authorization", "Bearer "),),
        "no scheme": (("authorization", token),),
        "padded before": (("authorization", f"Bearer  {token}"),),
        "padded after": (("authorization", f"Bearer {token} "),),
        "lower-case scheme": (("authorization", f"bearer {token}"),),
        "upper-case token": (("authorization", f"Bearer {token.upper()}"),),
        "doubled": (("authorization", f"Bearer {token}{token}"),),
        "doubled, comma": (("authorization", f"Bearer {token}, Bearer {token}"),),
        "right then wrong header": (*bearer(token), *bearer("wrong-token-0123456789abcdef")),
        "wrong then right header": (*bearer("wrong-token-0123456789abcdef"), *bearer(token)),
    }
    bodies = valid_bodies(wire)
    answers: dict[tuple[str, str], str] = {}
    with connect(runtime.address) as channel:
        for case, metadata in near_misses.items():
            for method in METHODS:
                call = channel.stream_stream(method, request_serializer=identity,
                                             response_deserializer=identity)
                try:
                    list(call(iter(bodies[method]), metadata=metadata, timeout=5.0))
                    answers[(case, method)] = "OK"
                except grpc.RpcError as exc:
                    answers[(case, method)] = exc.code().name
        refused = {k: v for k, v in answers.items() if v != "UNAUTHENTICATED"}
        assert not refused, f"near misses not refused as UNAUTHENTICATED: {refused}"
        health_works(channel, token)        # and no Shutdown went through
        sample_works(wire, channel, token)


# ----------------------------------------------------------------------------- b. the stall


@dataclass
class Held:
    """One call that sent its headers and holds its request body back."""

    method: str
    started: float
    call: Any
    ended: float = 0.0
    code: str = ""


def held_back(release: threading.Event) -> Iterator[bytes]:
    """A request stream that sends nothing, not even its end, until `release` is set."""
    release.wait()
    yield from ()


def hold_bodiless(channel: grpc.Channel, method: str, release: threading.Event,
                  metadata: Any, timeout: float) -> Held:
    call = channel.stream_stream(method, request_serializer=identity,
                                 response_deserializer=identity)(
        held_back(release), metadata=metadata, timeout=timeout)
    held = Held(method, time.monotonic(), call)

    def done(_: Any) -> None:
        held.ended = time.monotonic()
        held.code = call.code().name

    call.add_done_callback(done)
    return held


def test_bodiless_calls_without_a_token_are_refused_and_stall_nothing(
        wire: ModuleType, runtime: Ready, token: str) -> None:
    assert runtime.address
    release = threading.Event()
    channels = {m: connect(runtime.address) for m in METHODS}
    held: list[Held] = []
    failed: dict[str, str] = {}
    try:
        for method, channel in channels.items():
            held += [hold_bodiless(channel, method, release, (), 15.0) for _ in range(16)]
        time.sleep(0.5)
        with connect(runtime.address) as channel:      # the driver's own connection
            for name, probe in (("health", lambda: health_works(channel, token, 3.0)),
                                ("sample", lambda: sample_works(wire, channel, token, 8.0))):
                try:
                    probe()                             # each has its deadline: 3 s, 8 s
                except grpc.RpcError as exc:
                    failed[name] = f"{exc.code().name}: {exc.details()}"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not all(h.ended for h in held):
            time.sleep(0.05)
    finally:
        release.set()
        for h in held:
            h.call.cancel()
        for channel in channels.values():
            channel.close()
    assert not failed, f"authenticated calls failed while the bodiless ones were held: {failed}"
    unrefused: dict[str, int] = {}
    for h in held:
        if h.code != "UNAUTHENTICATED" or h.ended - h.started > 5.0:
            key = f"{h.method} {h.code or 'still open'}"
            unrefused[key] = unrefused.get(key, 0) + 1
    assert not unrefused, f"bodiless calls not refused (UNAUTHENTICATED) in 5 s: {unrefused}"


# ----------------------------------------------------------------------------- c. slow clients


def test_silent_and_trickling_calls_are_cut_by_the_server(
        wire: ModuleType, local_backend: LocalBackend, token: str) -> None:
    call_timeout_s, stream_idle_s = 1.0, 1.0
    spec = contract_spec(local_backend, role="any", MINIONS_CALL_TIMEOUT_S=str(call_timeout_s),
                         MINIONS_STREAM_IDLE_S=str(stream_idle_s))
    [instance] = start(local_backend, [spec])
    assert instance.address
    # The server is allowed "a few seconds" past its own limits; never the client's deadline.
    silent_bound, trickle_bound = stream_idle_s + 4.0, call_timeout_s + 10.0
    release = threading.Event()
    header = learn_bodies(wire)[0]
    endless = np.zeros((100_000, 2, 4), np.float32)    # far more pieces than the test waits

    def trickle() -> Iterator[bytes]:
        yield header
        for offset in range(0, endless.nbytes, 16):    # a piece every 0.3 s: never idle
            if release.wait(0.3):
                return
            piece = wire.ArrayChunk(name="batch/obs", dtype="<f4", offset=offset,
                                    data=bytes(16), shape=[] if offset else list(endless.shape))
            yield wire.LearnChunk(array=piece).SerializeToString()

    results: dict[str, tuple[float, str]] = {}

    def run(name: str, method: str, requests: Iterator[bytes], client_timeout: float) -> None:
        start = time.monotonic()
        call = channel.stream_stream(method, request_serializer=identity,
                                     response_deserializer=identity)
        try:
            list(call(requests, metadata=bearer(token), timeout=client_timeout))
            code = "OK"
        except grpc.RpcError as exc:
            code = exc.code().name
        results[name] = (time.monotonic() - start, code)

    with connect(instance.address) as channel:
        threads = [
            threading.Thread(target=run, args=("silent Sample", SAMPLE, held_back(release),
                                               silent_bound + 2.0)),
            threading.Thread(target=run, args=("trickled Learn", LEARN, trickle(),
                                               trickle_bound + 2.0)),
        ]
        try:
            for t in threads:
                t.start()
            for t in threads:
                t.join(trickle_bound + 5.0)
        finally:
            release.set()
        health_works(channel, token)
        sample_works(wire, channel, token)
    assert set(results) == {"silent Sample", "trickled Learn"}
    silent_s, silent_code = results["silent Sample"]
    trickle_s, trickle_code = results["trickled Learn"]
    assert silent_code != "OK" and silent_s < silent_bound, results
    assert trickle_code != "OK" and trickle_s < trickle_bound, results
    assert trickle_s > stream_idle_s, "the trickle was cut as idle, though it never was"


# ----------------------------------------------------------------------------- d. malformed


EXCEPTION_TEXT = re.compile(r"Traceback|File \"|[A-Za-z]+(Error|Exception)\b")


def quiet_refusal(thunk: Callable[[], object], *echoes: str) -> str:
    """The call's refusal message, or what is wrong with it: it must be INVALID_ARGUMENT
    with a short message of the runtime's own (no exception text, no echo of the input)."""
    try:
        thunk()
    except grpc.RpcError as error:
        details = error.details() or ""
        if error.code() != grpc.StatusCode.INVALID_ARGUMENT:
            return f"not quiet: {error.code().name}: {details[:160]}"
        if len(details) > 160 or EXCEPTION_TEXT.search(details) \
                or any(echo in details for echo in echoes):
            return f"not quiet: {details[:300]}"
        return details
    return "not quiet: answered OK"


def test_malformed_messages_are_refused_quietly_and_the_runtime_keeps_serving(
        wire: ModuleType, runtime: Ready, token: str) -> None:
    assert runtime.address
    garbage = [b"\x0a\xff\xff\xff\xff\x0fprobe-garbage-one", b"\xff\xff\xff\xff\xffprobe-two"]
    for kind in (wire.SampleRequest, wire.LearnChunk, wire.ShutdownRequest,
                 health_pb2.HealthCheckRequest):
        for body in garbage:
            with pytest.raises(DecodeError):
                kind.FromString(body)
    answers: dict[str, set[str]] = {}
    with connect(runtime.address) as channel:
        for method in METHODS:      # two different garbage bodies: one fixed message
            answers[f"garbage to {method}"] = {
                quiet_refusal(lambda m=method, b=body: raw_call(channel, m, b, bearer(token)),
                              "probe-")
                for body in garbage}

        deep = wire.SampleRequest.FromString(sample_body(wire))
        deep.workload_json = "[" * 100_000
        answers["deep-nested workload_json"] = {quiet_refusal(lambda: raw_call(
            channel, SAMPLE, deep.SerializeToString(), bearer(token)), "[[[[")}

        learn = channel.stream_unary(LEARN, request_serializer=identity,
                                     response_deserializer=identity)
        reply = wire.LearnReply.FromString(learn(iter(learn_bodies(wire)),
                                                 metadata=bearer(token), timeout=30.0))
        assert reply.stats.samples == 32            # the well-formed Learn is served
        answers["NaN kl_coef"] = {quiet_refusal(lambda: learn(
            iter(learn_bodies(wire, kl_coef=float("nan"))), metadata=bearer(token),
            timeout=30.0))}
        answers["out-of-range actions"] = {quiet_refusal(lambda: learn(
            iter(learn_bodies(wire, actions=np.full((16, 2), 987654, np.int64))),
            metadata=bearer(token), timeout=30.0), "987654")}
        health_works(channel, token)
        sample_works(wire, channel, token)
    unquiet = {case: sorted(a) for case, a in answers.items()
               if len(a) != 1 or next(iter(a)).startswith("not quiet")}
    assert not unquiet, f"not refused with one short, fixed INVALID_ARGUMENT message: {unquiet}"


# ----------------------------------------------------------------------------- e. binding


def test_a_public_bind_without_tls_is_refused_at_start(tmp_path: Path, token: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_")}
    env.update(MINIONS_TOKEN=token, MINIONS_HOST="0.0.0.0", MINIONS_PORT="0",
               MINIONS_ROLE="actor", MINIONS_IDLE_LIMIT_S="3", MINIONS_MAX_LIFETIME_S="10")
    proc = subprocess.Popen([sys.executable, "-m", "minions.runtime"], cwd=tmp_path, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        _, stderr = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2, stderr.decode()[-2000:]
    assert b"MINIONS_HOST" in stderr and b"TLS" in stderr
    assert b"Traceback" not in stderr


# ----------------------------------------------------------------------------- f. a token holder


def test_a_learner_takes_one_learn_stream_at_a_time(
        wire: ModuleType, runtime: Ready, token: str) -> None:
    """A second Learn stream while one is being received is refused at once, so no
    caller can make a learner buffer several batches; the first is still served."""
    assert runtime.address
    bodies = learn_bodies(wire)
    release = threading.Event()

    def first_then_wait() -> Iterator[bytes]:
        yield bodies[0]                  # the header: the stream is being received
        release.wait()
        yield from bodies[1:]

    with connect(runtime.address) as channel:
        learn = channel.stream_unary(LEARN, request_serializer=identity,
                                     response_deserializer=identity)
        first = learn.future(first_then_wait(), metadata=bearer(token), timeout=30.0)
        time.sleep(0.5)
        second = status_of(lambda: learn(iter(bodies), metadata=bearer(token), timeout=10.0))
        release.set()
        reply = wire.LearnReply.FromString(first.result())
    assert second.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, second.details()
    assert reply.stats.samples == 32


def test_the_secrets_are_not_in_the_functions_environment(runtime: Ready, token: str) -> None:
    """The local backend hands the token over stdin, not the environment block that
    /proc/PID/environ shows for the function's whole life."""
    pid = int(runtime.handle.private["pid"])
    environ = Path(f"/proc/{pid}/environ").read_bytes()
    assert token.encode() not in environ
    assert b"MINIONS_TOKEN" not in environ and b"MINIONS_SECRETS_FD=0" in environ
