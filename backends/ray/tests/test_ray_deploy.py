"""The real `minions deploy --backend ray` and `minions gc --backend ray` on an embedded Ray."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from minions import jsonl
from minions.testing import kill_resume
from minions_ray import procs
from minions_ray.backend import EMBEDDED_RECORD


def ray_pids() -> list[int]:
    """Live processes of any embedded Ray this backend started, or any runtime actor."""
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or procs.start_time(int(proc.name)) is None:
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if cmdline.startswith(b"ray::") or b"/tmp/minions-ray-" in cmdline:
            out.append(int(proc.name))
    return out


def gc(runs_root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "minions.cli", "gc", "--backend", "ray",
                           "--runs-root", str(runs_root), *args], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_cartpole_trains_to_the_target_on_ray(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    result = kill_resume.deploy(runs, "--backend", "ray", "--env", "CartPole-v1",
                                "--run-name", "e2e", "--target", "475", timeout=380)
    run_dir = runs / "e2e"
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = jsonl.read(run_dir / "metrics.jsonl")
    assert summary["target_reached"] and summary["stop_reason"] == "target reached"
    assert rows[-1]["reward_mean"] >= 475.0
    assert not (run_dir / EMBEDDED_RECORD).exists(), "close() removes the embedded Ray's record"
    assert ray_pids() == [], "nothing of the embedded Ray is left running after the run"


@pytest.mark.timeout(300)
def test_gc_removes_what_a_killed_driver_left(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    killed = kill_resume.start_and_kill(runs, "killed", 4.0, "--backend", "ray", "--env",
                                        "CartPole-v1", "--target", "1e9", "--max-rounds", "1000")
    assert killed, "the driver should have been killed mid-run"
    record = runs / "killed" / EMBEDDED_RECORD
    temp_dir = json.loads(record.read_text())["temp_dir"]
    assert procs.cluster_pids(temp_dir), "a SIGKILLed driver leaves Ray processes behind"
    result = gc(runs, "--run", "killed")
    assert result.returncode == 0, result.stderr[-3000:]
    assert procs.cluster_pids(temp_dir) == [], "gc stops every process of the dead Ray"
    assert not record.exists() and not Path(temp_dir).exists()
    assert ray_pids() == [], "no actor and no Ray process of the run is left"
