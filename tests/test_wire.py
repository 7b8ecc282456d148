"""One wire module: both ends take their names and limits from `minions.wire`, and the
driver's edge (minions.client) imports neither torch nor gymnasium."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest

from minions import serde, wire
from minions.client import FunctionClient, channel_options
from minions.config import WorkloadConfig
from minions.errors import FunctionError, WireError
from minions.protocol import SampleTask
from minions.runtime.functions import ActorFunction
from minions.runtime.server import server_options
from minions.runtime.settings import RuntimeSettings
from minions.v1 import function_pb2 as pb
from minions.v1 import function_pb2_grpc as pb_grpc

TOKEN = "wire-test-token-0123456789abcdef"
HEAVY = ("torch", "gymnasium")


def imported_modules(statement: str) -> list[str]:
    """The modules a fresh interpreter imports to run `statement` (-X importtime)."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-c", statement],
                          capture_output=True, text=True, timeout=120, check=True)
    names = []
    for line in done.stderr.splitlines():  # "import time: self | cumulative | name"
        if line.startswith("import time:") and line.count("|") == 2:
            name = line.rsplit("|", 1)[1].strip()
            if name != "imported package":  # the header line
                names.append(name)
    assert names, done.stderr[-2000:]
    return names


@pytest.mark.parametrize("module", ["minions.client", "minions.cli", "minions.runtime.settings"])
def test_the_drivers_control_path_imports_no_torch_nor_gymnasium(module: str) -> None:
    names = imported_modules(f"import {module}")
    assert module in names
    heavy = [n for n in names if n.split(".")[0] in HEAVY]
    assert not heavy, f"import {module} imports {heavy[:5]}"


def test_the_wire_module_imports_only_the_standard_library() -> None:
    names = imported_modules("import minions.wire")
    ours = {n for n in names if n.split(".")[0] in ("minions", "numpy", "grpc", *HEAVY)}
    assert ours == {"minions", "minions.wire"}


def test_both_ends_take_their_limits_from_the_wire_module() -> None:
    settings = RuntimeSettings.from_env({"MINIONS_TOKEN": TOKEN})
    assert settings == RuntimeSettings(token=TOKEN)
    assert (settings.max_message_bytes, settings.max_reply_bytes, settings.max_batch_bytes,
            settings.max_envs, settings.max_call_steps) == (
        wire.MAX_MESSAGE_BYTES, wire.MAX_REPLY_BYTES, wire.MAX_BATCH_BYTES,
        wire.MAX_ENVS, wire.MAX_CALL_STEPS)
    client, server = dict(channel_options()), dict(server_options(settings))
    assert client["grpc.max_send_message_length"] == server["grpc.max_receive_message_length"]
    assert client["grpc.max_receive_message_length"] == server["grpc.max_send_message_length"]
    defaults = inspect.signature(ActorFunction).parameters
    assert (defaults["max_envs"].default, defaults["max_call_steps"].default) == (
        wire.MAX_ENVS, wire.MAX_CALL_STEPS)
    assert serde.ArrayAssembler().max_total_bytes == wire.MAX_BATCH_BYTES


# ----------------------------------------------------------------------------- a real runtime


@pytest.fixture(scope="module")
def address(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A runtime process with default settings: the limits it enforces are the wire's."""
    port_file = tmp_path_factory.mktemp("wire") / "port"
    env = {**os.environ, "MINIONS_TOKEN": TOKEN, "MINIONS_ROLE": "actor",
           "MINIONS_PORT": "0", "MINIONS_PORT_FILE": str(port_file),
           "MINIONS_IDLE_LIMIT_S": "60"}
    proc = subprocess.Popen([sys.executable, "-m", "minions.runtime"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "the runtime did not start in 60 s"
            time.sleep(0.05)
        yield f"127.0.0.1:{Path(port_file).read_text()}"
    finally:
        proc.terminate()
        proc.wait(10)


def padded_task(message_bytes: int) -> SampleTask:
    """A Sample task whose request is exactly `message_bytes` long. It asks for no envs,
    so a runtime that reads it refuses it (INVALID_ARGUMENT) without building anything."""
    cfg = WorkloadConfig(hidden_sizes=(8,), num_envs=1, steps_per_env=1)
    n = message_bytes
    for _ in range(20):
        pad = {"pad": np.zeros(n, np.int8)}  # int8: never compressed, one byte a step
        task = SampleTask(cfg, "0" * 32, pad, seed=1, num_envs=0, steps_per_env=1)
        size = serde.sample_request_to_proto(task).ByteSize()
        if size == message_bytes:
            return task
        n += message_bytes - size
    raise AssertionError(f"no padding makes a {message_bytes}-byte request")


def test_a_message_over_the_limit_is_refused_at_both_ends_and_one_at_it_by_neither(
        address: str) -> None:
    limit = wire.MAX_MESSAGE_BYTES
    at, over = padded_task(limit), padded_task(limit + 1)
    client = FunctionClient("wire-test", address, TOKEN, 30.0)
    try:
        with pytest.raises(WireError, match=f"exceeds the {limit}-byte message limit"):
            client.sample(over, over.weights or {})  # the driver refuses to send it
        with pytest.raises(FunctionError, match="INVALID_ARGUMENT: num_envs 0"):
            client.sample(at, at.weights or {})  # sent, read, refused for its contents
    finally:
        client.close()
    # a client with a looser limit than the wire's gets the same answer from the runtime
    metadata = ((wire.TOKEN_HEADER, f"Bearer {TOKEN}"),)
    loose = [("grpc.max_send_message_length", 2 * limit)]
    with grpc.insecure_channel(address, options=loose) as channel:
        stub = pb_grpc.FunctionStub(channel)
        with pytest.raises(grpc.RpcError) as refused:
            list(stub.Sample(serde.sample_request_to_proto(over), metadata=metadata))
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.mark.parametrize("num_envs, steps, refused", [
    (wire.MAX_ENVS + 1, 1, f"outside 1..{wire.MAX_ENVS} (MINIONS_MAX_ENVS)"),
    (2, wire.MAX_CALL_STEPS // 2 + 1, f"outside 1..{wire.MAX_CALL_STEPS} (MINIONS_MAX_CALL_STEPS)"),
])
def test_a_sample_over_the_wires_env_limits_is_refused(
        address: str, num_envs: int, steps: int, refused: str) -> None:
    request = pb.SampleRequest(workload_json=WorkloadConfig().to_json(),
                               weights=pb.StateRef(hash="0" * 32, cached=True),
                               seed=1, num_envs=num_envs, steps_per_env=steps)
    with (grpc.insecure_channel(address, options=channel_options()) as channel,
          pytest.raises(grpc.RpcError) as info):
        list(pb_grpc.FunctionStub(channel).Sample(
            request, metadata=((wire.TOKEN_HEADER, f"Bearer {TOKEN}"),)))
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert refused in (info.value.details() or "")
