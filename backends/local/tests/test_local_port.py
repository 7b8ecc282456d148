"""How the local backend learns a runtime's port: from a pipe, never from a file
someone else could have written; a recorded port only when it is the runtime's own."""

from __future__ import annotations

import json
import os
import socket
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from minions.backend import BackendContext, InstanceState
from minions.errors import LaunchError
from minions.localproc import listens_on
from minions.placement import Credentials, Ready, wait_ready
from minions.testing.backend_contract import contract_spec, contract_token, start, tiny_sample
from minions_local import LocalBackend

CREDENTIALS = Credentials(contract_token())


def new_backend(tmp_path: Path) -> LocalBackend:
    """A backend as a (restarted) driver builds it: it knows only the run folder."""
    return LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="port"))


@pytest.fixture
def ready(tmp_path: Path) -> Iterator[Ready]:
    backend = new_backend(tmp_path)
    [instance] = start(backend, [contract_spec(backend)])
    try:
        yield instance
    finally:
        backend.stop([instance.handle])
        backend.close()


def record_of(tmp_path: Path, instance: Ready) -> Path:
    return tmp_path / "runs" / "port" / "instances" / f"{instance.instance_id}.json"


def test_the_port_comes_over_a_pipe_and_no_port_file_exists(tmp_path: Path,
                                                             ready: Ready) -> None:
    port = int(ready.address.rpartition(":")[2])
    pid = int(ready.handle.private["pid"])
    assert listens_on(pid, port)
    assert list((tmp_path / "runs").rglob("*.port")) == []
    environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    assert not [v for v in environ if v.startswith(b"MINIONS_PORT_FILE=")]
    assert any(v.startswith(b"MINIONS_PORT_FD=") for v in environ)
    record = record_of(tmp_path, ready)
    assert json.loads(record.read_text())["port"] == port   # for a driver restarted later
    assert stat.S_IMODE(record.stat().st_mode) == 0o600
    assert stat.S_IMODE(record.parent.stat().st_mode) == 0o700
    assert tiny_sample(ready, CREDENTIALS) == 16


def test_a_restarted_driver_uses_the_recorded_port_when_it_is_the_runtimes(
        tmp_path: Path, ready: Ready) -> None:
    restarted = new_backend(tmp_path)
    [found] = restarted.find("port")
    assert found == ready.handle                 # the same handle, from its record
    [seen] = restarted.observe([found])
    assert seen.state == InstanceState.RUNNING and seen.address == ready.address
    [again] = wait_ready(restarted, [found], 10.0, CREDENTIALS)
    assert isinstance(again, Ready), again
    assert again.address == ready.address and tiny_sample(again, CREDENTIALS) == 16


def test_a_recorded_port_that_is_not_the_runtimes_socket_is_refused(
        tmp_path: Path, ready: Ready) -> None:
    with socket.create_server(("127.0.0.1", 0)) as impostor:
        impostor.settimeout(0.5)
        fake_port = impostor.getsockname()[1]
        record = record_of(tmp_path, ready)
        record.write_text(json.dumps({**json.loads(record.read_text()), "port": fake_port}))
        restarted = new_backend(tmp_path)
        [found] = restarted.find("port")
        assert found.instance_id == ready.instance_id   # found (so gc stops it) ...
        [seen] = restarted.observe([found])
        assert seen.state == InstanceState.FAILED and seen.address is None  # ... never called
        assert f"says port {fake_port}" in seen.reason and "does not listen there" in seen.reason
        [result] = wait_ready(restarted, [found], 5.0, CREDENTIALS)
        assert isinstance(result, LaunchError)
        assert f"says port {fake_port}" in str(result) and "does not listen there" in str(result)
        with pytest.raises(TimeoutError):
            impostor.accept()                     # no connection, so no token, reached it


def test_records_in_a_folder_others_can_write_are_not_read(tmp_path: Path,
                                                           ready: Ready) -> None:
    instances = record_of(tmp_path, ready).parent
    os.chmod(instances, 0o777)
    try:
        assert new_backend(tmp_path).find("port") == []
    finally:
        os.chmod(instances, 0o700)
    assert [h.instance_id for h in new_backend(tmp_path).find("port")] == [ready.instance_id]
