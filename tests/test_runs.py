"""`minions runs`: every run under the root with how it ended; other folders ignored."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from minions import driver_mark
from minions.cli import main
from minions.errors import RunDirectoryError
from minions.localproc import start_time
from minions.trainer import Trainer
from tests.test_report import copy_run


def runs_table(root: Path) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["runs", "--root", str(root)], env={"COLUMNS": "250"})
    return result.exit_code, result.stdout


def with_summary(run: Path, **changes: object) -> None:
    summary = json.loads((run / "summary.json").read_text())
    summary.update(changes)
    (run / "summary.json").write_text(json.dumps(summary))


def test_runs_lists_each_run_with_its_state(trained_run: Path, tmp_path: Path) -> None:
    root = tmp_path / "runs"
    root.mkdir()
    for name in ("finished", "killed", "budget", "resumed-then-killed", "reached"):
        copy_run(trained_run, root / name, run_id=name)
    (root / "killed" / "summary.json").unlink()
    with_summary(root / "budget", stop_reason="budget")
    with_summary(root / "reached", stop_reason="target reached", target_reached=True)
    summary_time = (root / "resumed-then-killed" / "summary.json").stat().st_mtime
    os.utime(root / "resumed-then-killed" / "checkpoint.pt",
             (summary_time + 60, summary_time + 60))
    (root / "schedulers" / "cp").mkdir(parents=True)  # not a run folder: not listed
    (root / "schedulers" / "cp" / "best.pt").write_bytes(b"")

    code, out = runs_table(root)
    assert code == 0, out
    rows = {line.split()[0]: line for line in out.splitlines()
            if line.strip() and line.split()[0] in os.listdir(root)}
    assert set(rows) == {"finished", "killed", "budget", "resumed-then-killed", "reached"}
    assert "finished: round limit" in rows["finished"]
    assert "finished: target reached" in rows["reached"]
    assert "stopped by budget" in rows["budget"]
    assert "killed, resumable" in rows["killed"]
    assert "killed, resumable" in rows["resumed-then-killed"]
    for row in rows.values():
        assert "CartPole-v1" in row and "local" in row and "fixed" in row
        assert " 3 " in row  # rounds
    for name in ("killed", "resumed-then-killed"):
        assert f"resume with `minions deploy --resume {root / name}`" in out
    assert f"--resume {root / 'finished'}`" not in out


def test_runs_says_when_there_are_none(tmp_path: Path) -> None:
    (tmp_path / "runs" / "schedulers").mkdir(parents=True)
    code, out = runs_table(tmp_path / "runs")
    assert code == 0 and "no runs in" in out
    code, out = runs_table(tmp_path / "nowhere")
    assert code == 0 and "does not exist" in out


def _driven_by(run: Path, proc: subprocess.Popen[bytes]) -> None:
    """Make `proc` the run's recorded driver (as its own mark() would)."""
    start = start_time(proc.pid)
    (run / driver_mark.DRIVER_FILE).write_text(json.dumps({"pid": proc.pid,
                                                           "start_time": start}))


def test_a_run_with_a_live_driver_is_running_and_cannot_be_resumed(
        trained_run: Path, tmp_path: Path) -> None:
    root = tmp_path / "runs"
    root.mkdir()
    copy_run(trained_run, root / "live", run_id="live")
    (root / "live" / "summary.json").unlink()
    driver = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _driven_by(root / "live", driver)
        code, out = runs_table(root)
        assert code == 0 and "running" in out and "killed" not in out, out
        with pytest.raises(RunDirectoryError, match=f"driven by process {driver.pid}"):
            Trainer.resume(root / "live").run()
    finally:
        driver.kill()
        driver.wait()
    code, out = runs_table(root)  # the same record, its process gone: killed
    assert "killed, resumable" in out, out


def test_a_finished_run_leaves_no_driver_record(trained_run: Path) -> None:
    assert not (trained_run / driver_mark.DRIVER_FILE).exists()
    assert driver_mark.running(trained_run) is None
