"""Kill a real driver with SIGKILL, resume it, and compare with an unkilled run.

Used by tests/test_resume.py (a few kills) and `bench/reliability.py kills` (many,
at random points). Each run is the real `minions deploy` in a subprocess.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

DEPLOY = [sys.executable, "-m", "minions.cli", "deploy", "--no-progress"]


def deploy(runs_root: Path, *args: str, timeout: float = 600
           ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DEPLOY, "--runs-root", str(runs_root), *args], capture_output=True,
                          text=True, timeout=timeout, cwd=runs_root.parent)


def resume(run_dir: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DEPLOY, "--resume", str(run_dir)], capture_output=True, text=True,
                          timeout=timeout, cwd=run_dir.parent.parent)


def start_and_kill(runs_root: Path, run_name: str, kill_after_s: float, *args: str) -> bool:
    """Start a deploy and SIGKILL the driver `kill_after_s` after its first launch (its
    run folder and ledger exist by then); True if it was killed, False if it finished
    first. The driver's functions are left running, as after a crash."""
    proc = subprocess.Popen([*DEPLOY, "--runs-root", str(runs_root), "--run-name", run_name,
                             *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=runs_root.parent)
    launched = runs_root / run_name / "ledger-open.jsonl"
    while not launched.exists() and proc.poll() is None:
        time.sleep(0.01)
    try:
        proc.wait(timeout=kill_after_s)
        return False
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return True


@dataclass
class FinalState:
    round: int
    env_steps: int
    rewards: list[float]
    weights: dict[str, torch.Tensor]
    optimizer: dict[str, torch.Tensor]
    metric_rounds: list[int]

    def differences(self, other: FinalState) -> list[str]:
        """What differs from `other` (timing aside); empty when the runs match."""
        out = []
        for name in ("round", "env_steps", "rewards", "metric_rounds"):
            if getattr(self, name) != getattr(other, name):
                out.append(f"{name}: {getattr(self, name)} != {getattr(other, name)}")
        for group in ("weights", "optimizer"):
            mine, theirs = getattr(self, group), getattr(other, group)
            if mine.keys() != theirs.keys():
                out.append(f"{group}: different tensors")
                continue
            out += [f"{group}.{n} differs" for n in mine if not torch.equal(mine[n], theirs[n])]
        return out


def final_state(run_dir: Path) -> FinalState:
    import json

    data = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    rounds = [json.loads(line)["round"]
              for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return FinalState(int(data["round"]), int(data["env_steps"]), list(data["rewards"]),
                      data["weights"], data["optimizer"], rounds)

