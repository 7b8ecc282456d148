"""The run folder is private: 0700 folders, 0600 files, and refused when others can write it."""

from __future__ import annotations

import json
import os
import stat
import subprocess
from pathlib import Path

import pytest

from minions import rundir
from minions.errors import RunDirectoryError
from minions.testing.kill_resume import DEPLOY, deploy
from minions.trainer import Trainer

TINY = ("--backend", "local", "--actors", "1", "--num-envs", "2", "--steps-per-env", "32",
        "--epochs", "1")


def modes(run_dir: Path) -> dict[str, int]:
    """Every path under run_dir (and run_dir itself, as '.') with its permission bits."""
    found = {".": stat.S_IMODE(run_dir.stat().st_mode)}
    for path in run_dir.rglob("*"):
        found[str(path.relative_to(run_dir))] = stat.S_IMODE(path.lstat().st_mode)
    return found


def assert_private(run_dir: Path) -> None:
    wrong = {p: oct(m) for p, m in modes(run_dir).items()
             if m != (0o700 if (run_dir / p).is_dir() else 0o600)}
    assert wrong == {}


def test_a_run_folder_and_all_its_files_are_private_and_resume_still_works(
        tmp_path: Path) -> None:
    umask = os.umask(0o022)  # the usual umask: files of a plain open() come out 0644
    try:
        result = deploy(tmp_path / "runs", *TINY, "--run-name", "private", "--max-rounds", "1")
    finally:
        os.umask(umask)
    run_dir = tmp_path / "runs" / "private"
    assert result.returncode == 1, result.stderr[-3000:]   # ran its round, target not reached
    names = set(modes(run_dir))
    assert {"config.json", "metrics.jsonl", "ledger.jsonl", "ledger-open.jsonl",
            "checkpoint.pt", "summary.json", "logs", "instances"} <= names
    assert any(n.startswith("logs/") and n.endswith(".log") for n in names)
    assert_private(run_dir)
    # a run folder an older minions left 0755 / 0644 is the user's: it resumes, tightened
    os.chmod(run_dir, 0o755)
    os.chmod(run_dir / "metrics.jsonl", 0o644)
    result = subprocess.run([*DEPLOY, "--resume", str(run_dir), "--max-rounds", "2"],
                            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 1, result.stderr[-3000:]
    assert json.loads((run_dir / "summary.json").read_text())["rounds"] == 2
    assert_private(run_dir)


@pytest.mark.parametrize("mode, who", [(0o777, "its group and everyone"),
                                       (0o720, "its group"), (0o702, "everyone")])
def test_a_run_folder_others_can_write_is_refused(tmp_path: Path, mode: int, who: str) -> None:
    run_dir = tmp_path / "runs" / "planted"
    run_dir.mkdir(parents=True)
    os.chmod(run_dir, mode)
    result = deploy(tmp_path / "runs", *TINY, "--run-name", "planted", "--max-rounds", "1")
    assert result.returncode == 2, result.stderr[-3000:]
    assert f"{run_dir} is writable by {who}" in result.stderr
    assert "chmod 700" in result.stderr and "Traceback" not in result.stderr
    assert list(run_dir.iterdir()) == []           # nothing written, nothing launched


def test_a_run_folder_someone_else_owns_is_refused_for_a_run_and_a_resume(
        tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("giving a folder to another user needs root")
    run_dir = tmp_path / "runs" / "theirs"
    run_dir.mkdir(parents=True, mode=0o700)
    (run_dir / "config.json").write_text("{}")
    os.chown(run_dir, 4242, 4242)
    with pytest.raises(RunDirectoryError, match="belongs to user id 4242, not to you"):
        rundir.open_run_dir(run_dir)
    with pytest.raises(RunDirectoryError, match="belongs to user id 4242"):
        Trainer.resume(run_dir)                   # refused before its config.json is read


def test_a_runs_root_others_can_rename_run_folders_in_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "shared"
    root.mkdir()
    os.chmod(root, 0o777)
    with pytest.raises(RunDirectoryError, match="without the sticky bit"):
        rundir.open_run_dir(root / "run")
    assert not (root / "run").exists()
    os.chmod(root, 0o1777)                        # like /tmp: others cannot rename ours
    assert stat.S_IMODE(rundir.open_run_dir(root / "run").stat().st_mode) == 0o700


def test_private_files_are_0600_even_when_they_existed_with_the_umasks_mode(
        tmp_path: Path) -> None:
    path = tmp_path / "old.jsonl"
    path.write_text("")
    os.chmod(path, 0o644)
    with rundir.open_private(path, "a") as fh:
        fh.write("{}\n")
    rundir.write_private(tmp_path / "new.json", "{}")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "new.json").stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
