"""The runtime stops itself: idle limit, maximum lifetime, Shutdown, SIGTERM."""

from __future__ import annotations

import time

import pytest

from minions.backend import Handle, InstanceState
from minions.client import FunctionClient
from minions.errors import ConfigError
from minions.runtime.settings import RuntimeSettings
from minions.testing.backend_contract import contract_spec, start
from minions_local import LocalBackend


def wait_stopped(backend: LocalBackend, handle: Handle, within: float) -> float:
    began = time.monotonic()
    while time.monotonic() - began < within:
        [seen] = backend.observe([handle])
        if seen.state == InstanceState.STOPPED:
            return time.monotonic() - began
        time.sleep(0.1)
    raise AssertionError(f"instance still running after {within} s")


@pytest.mark.parametrize("limit", ["MINIONS_IDLE_LIMIT_S", "MINIONS_MAX_LIFETIME_S"])
def test_runtime_exits_by_itself(local_backend: LocalBackend, limit: str) -> None:
    [ready] = start(local_backend, [contract_spec(local_backend, **{limit: "1.5"})])
    wait_stopped(local_backend, ready.handle, within=15.0)
    log = (local_backend.context.runs_root / ready.handle.run_id / "logs"
           / f"{ready.instance_id}.log").read_text()
    assert ("idle for more than" if "IDLE" in limit else "maximum lifetime") in log
    local_backend.stop([ready.handle])


def test_shutdown_call_stops_the_runtime(local_backend: LocalBackend, token: str) -> None:
    [ready] = start(local_backend, [contract_spec(local_backend)])
    client = FunctionClient(ready.instance_id, ready.address, token, 10.0)
    client.shutdown("test")
    client.close()
    wait_stopped(local_backend, ready.handle, within=10.0)
    local_backend.stop([ready.handle])


def test_stop_stops_the_process_group(local_backend: LocalBackend) -> None:
    [ready] = start(local_backend, [contract_spec(local_backend)])
    started = time.monotonic()
    local_backend.stop([ready.handle])
    assert time.monotonic() - started < 5.0
    [seen] = local_backend.observe([ready.handle])
    assert seen.state == InstanceState.STOPPED
    assert local_backend.find(None) == []


def test_runtime_refuses_to_start_without_a_token() -> None:
    with pytest.raises(ConfigError, match="MINIONS_TOKEN"):
        RuntimeSettings.from_env({"MINIONS_TOKEN": "short"})
    with pytest.raises(ConfigError, match="MINIONS_IDLE_LIMIT_S"):
        RuntimeSettings.from_env({"MINIONS_TOKEN": "x" * 32, "MINIONS_IDLE_LIMIT_S": "soon"})
