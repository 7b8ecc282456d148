"""Which process drives a run: `RUN_DIR/driver.json` while its driver is alive.

The driver writes its pid and the kernel's start time of that pid when it
opens the run folder, and removes the file however it ends, short of a
SIGKILL. So a run folder with the file and a live process of that pid and
start time is running now (a pid the kernel reused has another start time);
with the file and no such process, its driver was killed. `minions runs`
and `minions report` tell the two apart with it, and `--resume` refuses a
run that another driver is still driving: two drivers of one run would both
launch, bill and checkpoint it.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from minions import rundir
from minions.localproc import process_is, start_time

DRIVER_FILE = "driver.json"


def mark(run_dir: Path) -> None:
    """Record this process as the run's driver."""
    pid = os.getpid()
    rundir.write_private(run_dir / DRIVER_FILE,
                         json.dumps({"pid": pid, "start_time": start_time(pid)}))


def clear(run_dir: Path) -> None:
    """Remove the record, if it is this process's."""
    if running(run_dir) == os.getpid():
        with contextlib.suppress(OSError):
            (run_dir / DRIVER_FILE).unlink()


def running(run_dir: Path) -> int | None:
    """The pid of the run's live driver, or None (no record, or its driver is gone)."""
    try:
        data = json.loads((run_dir / DRIVER_FILE).read_text())
        pid = int(data["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return pid if process_is(pid, data.get("start_time")) else None
