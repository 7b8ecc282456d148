"""Which TCP ports a process listens on, read from Linux's /proc.

A port read back from a file is only as trustworthy as the file; before the
driver sends the run's token to a recorded port it checks that the socket
listening there is one of the runtime process's own open files.
"""

from __future__ import annotations

import os
from pathlib import Path

TCP_LISTEN = "0A"
"""The `st` column of /proc/net/tcp for a socket in LISTEN."""


def socket_inodes(pid: int) -> set[int]:
    """Inodes of the sockets among `pid`'s open files (empty if it cannot be read)."""
    inodes = set()
    try:
        names = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return set()
    for name in names:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{name}")
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:[") and target.endswith("]"):
            inodes.add(int(target[len("socket:["):-1]))
    return inodes


def listening_inodes(pid: int, port: int) -> set[int]:
    """Inodes of the TCP sockets (v4 and v6) listening on `port` in `pid`'s network."""
    found = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) < 10 or fields[3] != TCP_LISTEN:
                continue
            if int(fields[1].rpartition(":")[2], 16) == port:
                found.add(int(fields[9]))
    return found


def listens_on(pid: int, port: int) -> bool:
    """True when a socket listening on TCP `port` is an open file of process `pid`."""
    return bool(listening_inodes(pid, port) & socket_inodes(pid))
