"""Processes of an embedded Ray, found by the temporary folder it was started in.

Ray renames its processes (`ray::DashboardAgent`, `ray::RuntimeActor`), so a
command line does not always name the cluster; but every one of them keeps log
files open under the cluster's session folder, inside the temporary folder the
driver chose. A process belongs to the cluster when its command line or one of
its open files lies under that folder. Pure /proc reading, no Ray.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path


def start_time(pid: int) -> int | None:
    """The process's start time in clock ticks (/proc/PID/stat field 22); None if gone.
    With the pid it names one process for good: a reused pid has another start time."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rpartition(")")[2].split()
    if fields[0] == "Z":
        return None
    return int(fields[19])


def alive(pid: int, started: int | None) -> bool:
    now = start_time(pid)
    return now is not None and (started is None or now == started)


def _uses(pid: int, folder: str) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    if folder.encode() in cmdline:
        return True
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        with contextlib.suppress(OSError):
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(folder):
                return True
    return False


def cluster_pids(temp_dir: str) -> list[int]:
    """Live processes (not this one) that belong to the Ray started in `temp_dir`."""
    folder = temp_dir.rstrip("/") + "/"
    me = os.getpid()
    return sorted(int(p.name) for p in Path("/proc").iterdir()
                  if p.name.isdigit() and int(p.name) != me
                  and start_time(int(p.name)) is not None and _uses(int(p.name), folder))


def stop_cluster(temp_dir: str, grace_s: float = 3.0) -> list[int]:
    """SIGTERM every process of the Ray in `temp_dir`, SIGKILL what is left after
    `grace_s`; returns the pids it signalled."""
    pids = cluster_pids(temp_dir)
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(start_time(p) is not None for p in pids):
        time.sleep(0.05)
    for pid in cluster_pids(temp_dir):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    return pids
