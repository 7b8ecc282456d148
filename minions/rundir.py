"""The run folder is private: 0700, its files 0600, refused when others could write it.

The driver reads back what it wrote there (instance records, checkpoints,
the ledger) and acts on it: whoever could write the folder could point the
driver at their own processes or read the run's files. So every folder a
run creates is 0700 and every file 0600, and an existing folder (a resumed
run, or one somebody created first under a predictable run name) is used
only when it is the current user's and no one else can write it. The runs
root must not let others rename a run folder away either.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path
from typing import IO, Any

from minions.errors import RunDirectoryError

DIR_MODE = 0o700
FILE_MODE = 0o600


def open_run_dir(run_dir: Path) -> Path:
    """Create the run folder 0700 under a safe runs root, or check an existing one."""
    root = run_dir.parent
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirectoryError(
            f"cannot write the run folder {run_dir}: cannot create {root} ({exc.strerror}); "
            "pass --runs-root with a folder you can write") from exc
    _check_root(root)
    return private_dir(run_dir)


def private_dir(path: Path) -> Path:
    """Create `path` 0700, or check that the existing one is the user's alone.

    A folder of the user's that others cannot write (an older minions made it
    0755) is tightened to 0700.
    """
    try:
        path.mkdir(mode=DIR_MODE, exist_ok=True)
    except OSError as exc:
        raise RunDirectoryError(
            f"cannot write the run folder {path}: {exc.strerror}; pass --runs-root with a "
            "folder you can write") from exc
    if stat.S_IMODE(check_private(path).st_mode) != DIR_MODE:
        os.chmod(path, DIR_MODE)
    return path


def check_private(path: Path) -> os.stat_result:
    """Raise RunDirectoryError unless `path` is a folder of the user's that no one else
    can write; return its stat."""
    st = _own_stat(path)
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise RunDirectoryError(
            f"{path} is writable by {_writers(st.st_mode)} (mode {stat.S_IMODE(st.st_mode):o}), "
            "so someone else could change what the driver reads from it; check its contents, "
            f"then `chmod 700 {path}`, or pick another --run-name")
    return st


def _own_stat(path: Path) -> os.stat_result:
    """The folder's stat; refuses one (or a link to one) that is not the user's."""
    try:
        link = path.lstat()
        st = path.stat() if stat.S_ISLNK(link.st_mode) else link
    except OSError as exc:
        raise RunDirectoryError(f"cannot read the run folder {path}: {exc.strerror}") from exc
    for found in (link, st):
        if found.st_uid != os.geteuid():
            raise RunDirectoryError(
                f"{path} belongs to user id {found.st_uid}, not to you ({os.geteuid()}): "
                "someone else created it first; pick another --run-name or --runs-root")
    if not stat.S_ISDIR(st.st_mode):
        raise RunDirectoryError(f"{path} is not a folder; pick another --run-name")
    return st


def _check_root(root: Path) -> None:
    """Refuse a runs root that others may rename run folders in (no sticky bit)."""
    st = root.stat()
    if st.st_uid not in (os.geteuid(), 0):
        raise RunDirectoryError(
            f"the runs folder {root} belongs to user id {st.st_uid}, who could replace the run "
            "folders in it; pass --runs-root with a folder of your own")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise RunDirectoryError(
            f"the runs folder {root} is writable by {_writers(st.st_mode)} without the sticky "
            "bit, so someone else could replace a run folder in it; `chmod go-w "
            f"{root}` (or `chmod +t`), or pass --runs-root with a folder of your own")


def _writers(mode: int) -> str:
    return " and ".join(who for who, bit in (("its group", stat.S_IWGRP),
                                              ("everyone", stat.S_IWOTH)) if mode & bit)


def _private_opener(path: str, flags: int) -> int:
    fd = os.open(path, flags, FILE_MODE)
    try:
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) != FILE_MODE:
            os.fchmod(fd, FILE_MODE)  # a file an older minions wrote with the umask's mode
    except OSError:
        os.close(fd)
        raise
    return fd


def open_private(path: Path, mode: str = "a") -> IO[Any]:
    """`open(path, mode)` for writing, the file created (or reset to) 0600."""
    return open(path, mode, opener=_private_opener)


def write_private(path: Path, data: str | bytes) -> None:
    """Write a whole file 0600 atomically (a temporary file renamed over it)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open_private(tmp, "wb" if isinstance(data, bytes) else "w") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
