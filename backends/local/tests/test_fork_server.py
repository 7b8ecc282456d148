"""The local backend's fork server: forked runtimes are spawned runtimes in every way
that matters (they serve, keep their secrets out of /proc, are found by their command
line and their pid's start time, stop, and outlive a killed driver), and the template
itself goes with its driver."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from minions.backend import BackendContext, InstanceState
from minions.client import FunctionClient
from minions.config import WorkloadConfig
from minions.localproc import find_pid, process_is, process_matches, start_time
from minions.placement import Ready
from minions.protocol import LearnTask
from minions.runtime.forkserver import fork_safe
from minions.serde import state_hash
from minions.testing.backend_contract import (
    contract_credentials,
    contract_spec,
    contract_token,
    start,
    tiny_sample,
)
from minions.workload.envs import describe
from minions.workload.policy import ActorCritic
from minions.workload.ppo import make_optimizer
from minions.workload.state import optimizer_to_arrays, weights_to_arrays
from minions_local import LocalBackend

pytestmark = pytest.mark.timeout(180)


def new_backend(tmp_path: Path, **options: object) -> LocalBackend:
    return LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="fork",
                                       options=options))


@pytest.fixture
def backend(tmp_path: Path) -> Iterator[LocalBackend]:
    backend = new_backend(tmp_path)
    yield backend
    backend.stop(backend.find(None))
    backend.close()


def parent_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])


def template_pids(tmp_path: Path) -> list[int]:
    return [json.loads(p.read_text())["pid"]
            for p in (tmp_path / "runs" / "fork" / "forkserver").glob("*.json")]


def wait_gone(pid: int, started: int | None, timeout_s: float = 10.0) -> bool:
    limit = time.monotonic() + timeout_s
    while process_is(pid, started):
        if time.monotonic() > limit:
            return False
        time.sleep(0.05)
    return True


def tiny_learn(instance: Ready) -> int:
    """One real Learn call on a CartPole batch; returns the samples it learned from."""
    cfg = WorkloadConfig(hidden_sizes=(8,))
    space = describe(cfg.env_id)
    model = ActorCritic(space, cfg.hidden_sizes)
    weights = weights_to_arrays(model)
    optimizer = optimizer_to_arrays(model, make_optimizer(model, cfg))
    batch = {
        "obs": np.zeros((16, 2, *space.obs_shape), np.float32),
        "actions": np.zeros((16, 2), np.int64), "logp": np.full((16, 2), -0.69, np.float32),
        "values": np.zeros((16, 2), np.float32), "rewards": np.ones((16, 2), np.float32),
        "bootstrap": np.zeros((16, 2), np.float32), "dones": np.zeros((16, 2), np.bool_),
        "last_values": np.zeros(2, np.float32)}
    client = FunctionClient(instance.instance_id, instance.address, contract_token(), 60.0)
    try:
        result = client.learn(LearnTask(cfg, state_hash(weights, optimizer), None, None, batch,
                                        0.0, 1), weights, optimizer)
    finally:
        client.close()
    assert all(np.isfinite(w).all() for w in result.weights.values())
    return result.stats.samples


def test_a_forked_instance_is_a_runtime_in_every_way(tmp_path: Path,
                                                     backend: LocalBackend) -> None:
    actor, learner = start(backend, [contract_spec(backend), contract_spec(backend, "learner")])
    [template] = template_pids(tmp_path)
    for ready in (actor, learner):
        pid = int(ready.handle.private["pid"])
        assert parent_of(pid) == template, "forked by the run's template, not spawned"
        assert ready.handle.private["start_time"] == start_time(pid)
        # its own session and process group: a stop reaches it, a Ctrl-C does not
        assert os.getsid(pid) == pid and os.getpgid(pid) == pid
        # the secrets never sit in an environment block; the block is a runtime's
        environ = Path(f"/proc/{pid}/environ").read_bytes()
        assert contract_token().encode() not in environ and b"MINIONS_TOKEN" not in environ
        assert b"MINIONS_SECRETS_FD=0" in environ.split(b"\0")
        assert f"MINIONS_INSTANCE_ID={ready.instance_id}".encode() in environ.split(b"\0")
        # found by its command line, rewritten to a spawned runtime's
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        assert cmdline[1:6] == [b"-P", b"-m", b"minions.runtime", b"--instance-id",
                                ready.instance_id.encode()]
        assert process_matches(pid, ready.instance_id)
        assert find_pid(ready.instance_id, time.time()) == pid
        assert (tmp_path / "runs" / "fork" / "logs" / f"{ready.instance_id}.log").stat().st_size
    assert tiny_sample(actor, contract_credentials(backend)) == 16
    assert tiny_learn(learner) == 32
    backend.stop([actor.handle, learner.handle])
    for ready in (actor, learner):
        assert not process_is(int(ready.handle.private["pid"]),
                              ready.handle.private["start_time"]), "stop() kills it"
    assert all(o.state == InstanceState.STOPPED
               for o in backend.observe([actor.handle, learner.handle]))
    assert backend.find("fork") == []
    backend.close()
    assert wait_gone(template, None if not template else start_time(template)), \
        "close() stops the template"
    assert template_pids(tmp_path) == []


def test_a_stop_right_after_place_leaves_no_process(backend: LocalBackend) -> None:
    """A run that ends while its instances are being placed stops them before they are
    ready. The fork's reply waits for the child's own session, so the stop's signal to
    its group reaches it (before, on a loaded machine, a stop could find no group yet,
    take the child for gone and leave it running)."""
    for _ in range(5):
        handles = backend.place([contract_spec(backend) for _ in range(2)])
        for handle in handles:
            pid = int(handle.private["pid"])
            assert "start_time" in handle.private, "forked, not spawned"
            assert os.getsid(pid) == pid, "it leads its own session once place returns"
        backend.stop(handles)
        for handle in handles:
            assert not process_is(int(handle.private["pid"]), handle.private["start_time"])


DRIVER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    from minions.backend import BackendContext
    from minions.testing.backend_contract import contract_spec, start
    from minions_local import LocalBackend

    backend = LocalBackend(BackendContext(runs_root=Path(sys.argv[1]), run_id="fork"))
    ready = start(backend, [contract_spec(backend), contract_spec(backend)])
    print(json.dumps([r.handle.to_record() for r in ready]), flush=True)
    time.sleep(600)
""")


def test_a_killed_drivers_instances_live_on_and_are_found_and_its_template_exits(
        tmp_path: Path) -> None:
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path / "runs")],
                              stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert driver.stdout is not None
        records = json.loads(driver.stdout.readline())
        [template] = template_pids(tmp_path)
        template_started = start_time(template)
        pids = [(r["private"]["pid"], r["private"]["start_time"]) for r in records]
    finally:
        driver.kill()  # SIGKILL: no cleanup runs in the driver
        driver.wait(30)
    assert wait_gone(template, template_started, 5.0), "the template exits with its driver"
    assert all(process_is(pid, started) for pid, started in pids), \
        "instances outlive a killed driver, as spawned ones do"
    fresh = new_backend(tmp_path)
    found = fresh.find("fork")
    assert {h.instance_id for h in found} == {r["instance_id"] for r in records}
    assert template_pids(tmp_path) == [], "a dead template's record is dropped"
    fresh.stop(found)
    assert not any(process_is(pid, started) for pid, started in pids)
    assert fresh.find("fork") == []


def test_an_orphaned_template_is_stopped_by_find(tmp_path: Path) -> None:
    """A template whose driver is gone but that did not exit (stopped, say) is killed
    by the next find (so by gc and by a resumed driver)."""
    backend = new_backend(tmp_path)
    [ready] = start(backend, [contract_spec(backend)])
    [template] = template_pids(tmp_path)
    started = start_time(template)
    os.kill(template, signal.SIGSTOP)  # it cannot notice anything now
    record = tmp_path / "runs" / "fork" / "forkserver" / f"{template}.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "driver_pid": 1}))
    fresh = new_backend(tmp_path)
    [found] = fresh.find("fork")
    assert found.instance_id == ready.instance_id
    assert wait_gone(template, started, 5.0) and not record.exists()
    fresh.stop([found])
    backend.close()


def test_fork_server_false_spawns(tmp_path: Path) -> None:
    backend = new_backend(tmp_path, fork_server=False)
    [ready] = start(backend, [contract_spec(backend)])
    try:
        pid = int(ready.handle.private["pid"])
        assert parent_of(pid) == os.getpid() and "start_time" not in ready.handle.private
        assert not (tmp_path / "runs" / "fork" / "forkserver").exists()
        assert tiny_sample(ready, contract_credentials(backend)) == 16
    finally:
        backend.stop([ready.handle])
        backend.close()


def test_a_template_that_fails_falls_back_to_spawn(tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    python = tmp_path / "python"   # a Python whose fork server dies during its imports
    python.write_text(f'#!/bin/sh\n[ "$3" = minions.runtime.forkserver ] && exit 3\n'
                      f'exec {sys.executable} "$@"\n')
    python.chmod(0o700)
    backend = new_backend(tmp_path, python=str(python))
    [ready] = start(backend, [contract_spec(backend)])
    try:
        assert "spawned instead" in caplog.text and "start_time" not in ready.handle.private
        assert tiny_sample(ready, contract_credentials(backend)) == 16
    finally:
        backend.stop([ready.handle])
        backend.close()


def test_the_fork_safety_check_sees_a_running_thread() -> None:
    assert fork_safe() is None or "threads" in str(fork_safe())
    release = threading.Event()
    thread = threading.Thread(target=release.wait)
    thread.start()
    try:
        assert "Python threads" in str(fork_safe())
    finally:
        release.set()
        thread.join()
