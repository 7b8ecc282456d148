"""The local backend's instance records: what find (and so gc) finds."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from minions.backend import BackendContext, Handle, Resources
from minions_local import LocalBackend


def record_without_pid(instance_id: str, requested_at: float) -> dict[str, object]:
    """The record `place` writes before the process exists (no pid in `private` yet)."""
    return Handle(instance_id, "rec", "actor", Resources(1.0, 1.0), requested_at).to_record()


def test_a_record_without_a_pid_finds_a_process_that_execs_late(tmp_path: Path) -> None:
    """A driver interrupted inside Popen leaves a record with no pid while its child
    is still between fork and exec (the parent's command line, not yet the runtime's):
    find looks again for a young record, finds the process, and gc stops it."""
    backend = LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="rec"))
    instance_id = "actor-0123456789"
    record = tmp_path / "runs" / "rec" / "instances" / f"{instance_id}.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps(record_without_pid(instance_id, time.time())))
    spawned: list[subprocess.Popen[bytes]] = []

    def exec_late() -> None:
        time.sleep(0.5)
        spawned.append(subprocess.Popen(
            [sys.executable, "-c", "import time; time.sleep(60)", instance_id],
            start_new_session=True))

    starter = threading.Thread(target=exec_late)
    starter.start()
    try:
        [found] = backend.find("rec")
        starter.join()  # find may see the child before Popen has returned it to the thread
        assert found.instance_id == instance_id
        assert found.private["pid"] == spawned[0].pid
        backend.stop([found])
        assert spawned[0].wait(10) is not None
        assert backend.find("rec") == []
    finally:
        for proc in spawned:
            proc.kill()


def test_a_record_without_a_pid_or_a_process_is_skipped_then_dropped(tmp_path: Path) -> None:
    backend = LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="rec"))
    record = tmp_path / "runs" / "rec" / "instances" / "actor-never.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps(record_without_pid("actor-never", time.time() - 5.0)))
    assert backend.find("rec") == [] and record.exists()       # it may still start
    record.write_text(json.dumps(record_without_pid("actor-never", time.time() - 60.0)))
    assert backend.find("rec") == [] and not record.exists()   # it never started
