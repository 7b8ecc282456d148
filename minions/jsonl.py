"""JSON Lines files of a run (metrics.jsonl, ledger.jsonl, ledger-open.jsonl).

One record per line, appended as the run goes, so a crash loses at most the
line being written: `read` skips a torn last line.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

from minions import rundir
from minions.errors import RunDirectoryError


def append(path: Path, record: dict[str, Any]) -> None:
    """Append one record (the file is 0600); a failed write becomes a RunDirectoryError
    naming the file."""
    try:
        with rundir.open_private(path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
    except OSError as exc:
        raise RunDirectoryError(
            f"could not write {path}: {os.strerror(exc.errno or errno.EIO)}; free space or fix "
            f"permissions, then continue with `minions deploy --resume {path.parent}`") from exc


def read(path: Path) -> list[dict[str, Any]]:
    """The records of a file; a last line torn by a crash mid-write is skipped."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    records = []
    for i, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise
    return records
