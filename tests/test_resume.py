"""Whole-run resume: a driver killed with SIGKILL continues to the same final state."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from minions.backend import Handle, Resources
from minions.billing import Ledger, read_ledger
from minions.errors import ConfigError, RecoveryError
from minions.recovery import (
    CHECKPOINT,
    RunDirectoryError,
    TrainingState,
    load_checkpoint,
    save_checkpoint,
)
from minions.scheduling import RoundState
from minions.testing.kill_resume import DEPLOY, deploy, final_state, resume, start_and_kill
from minions.workload.normalize import RunningMeanStd
from minions_local.config import ACI_LINUX_EAST_US as PRICES
from tests.conftest import run_instance_ids, runtime_pids

RUN = ("--max-rounds", "3", "--actors", "2", "--target", "1000", "--steps-per-env", "256",
       "--scheduler", "adapt", "--max-actors", "3", "--normalize-obs", "--scale-rewards",
       "--continue-episodes")
"""Episodes carried across rounds too: the resumed run must go on from the checkpoint's."""


def wait_for_rounds(run_dir: Path, rounds: int, log: Path, timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    path = run_dir / "metrics.jsonl"
    while time.monotonic() < deadline:
        if path.exists() and len(path.read_text().splitlines()) >= rounds:
            return
        time.sleep(0.05)
    raise AssertionError(f"{run_dir} did not reach round {rounds}: {log.read_text()[-2000:]}")


@pytest.mark.slow
def test_killed_driver_resumes_to_the_state_of_an_unkilled_run(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    reference = deploy(runs, "--run-name", "ref", *RUN)
    assert reference.returncode == 1, reference.stderr[-2000:]  # round limit, target unreachable

    # kill the driver right after its first round's checkpoint, mid-run
    proc = subprocess.Popen([*DEPLOY, "--runs-root", str(runs), "--run-name", "k", *RUN],
                            stdout=subprocess.DEVNULL, stderr=(tmp_path / "k.log").open("w"),
                            cwd=tmp_path)
    wait_for_rounds(runs / "k", 1, log=tmp_path / "k.log")
    proc.kill()
    proc.wait()
    left = run_instance_ids(runs / "k")
    assert runtime_pids(left), "the killed driver left its functions running, as a crash would"
    launched_before = {r["instance_id"] for r in read_ledger(runs / "k" / "ledger-open.jsonl")}

    done = resume(runs / "k")
    assert done.returncode == 1, done.stderr[-2000:]
    assert "resuming run k" in done.stderr
    assert final_state(runs / "k").differences(final_state(runs / "ref")) == []
    assert runtime_pids(run_instance_ids(runs / "k")) == []
    # every instance the killed driver launched is billed exactly once
    billed = [r["instance_id"] for r in read_ledger(runs / "k" / "ledger.jsonl")]
    assert sorted(billed) == sorted(set(billed)) and launched_before <= set(billed)
    summary = json.loads((runs / "k" / "summary.json").read_text())
    assert summary["cost"] == pytest.approx(sum(r["cost"] for r in
                                                read_ledger(runs / "k" / "ledger.jsonl")))


@pytest.mark.slow
def test_resume_after_a_kill_before_any_checkpoint(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    args = ("--max-rounds", "1", "--actors", "1", "--target", "1000", "--steps-per-env", "64")
    assert start_and_kill(runs, "early", 0.0, *args)  # at its first launch, before round 1
    done = resume(runs / "early")
    assert done.returncode == 1, done.stderr[-2000:]
    assert final_state(runs / "early").round == 1
    assert runtime_pids(run_instance_ids(runs / "early")) == []


def _state(round_: int) -> TrainingState:
    return TrainingState(
        round=round_, env_steps=10 * round_, weights={"w": np.full(3, round_, np.float32)},
        optimizer={"o": np.zeros(2, np.float32)}, kl_coef=0.2,
        round_state=RoundState(round_, 0.1, 5.0, 0.01, 1.0, 2.0, 3.0, 0.9, 8),
        obs_rms=RunningMeanStd((3,)), ret_rms=RunningMeanStd(()), rewards=[1.0, 2.0],
        scheduler={"rewards": [1.0]}, elapsed=4.5,
        env_states=[{"0/obs": np.full(4, round_, np.float32), "0/ale.state":
                     np.arange(5, dtype=np.uint8), "0/length": np.array(7, np.int64)}])


def test_checkpoint_round_trip_and_version_refusal(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, "r", "{}", _state(2))
    back = load_checkpoint(tmp_path, "{}")
    assert back is not None and back.round == 2 and back.scheduler == {"rewards": [1.0]}
    assert back.round_state == _state(2).round_state and back.elapsed == 4.5
    np.testing.assert_array_equal(back.weights["w"], np.full(3, 2, np.float32))
    [state] = back.env_states
    assert {k: (v.dtype, v.tolist()) for k, v in state.items()} == \
        {k: (v.dtype, v.tolist()) for k, v in _state(2).env_states[0].items()}
    with pytest.raises(RecoveryError, match="another workload"):
        load_checkpoint(tmp_path, '{"env_id": "x"}')
    data = torch.load(tmp_path / CHECKPOINT, weights_only=True)
    data["format"] = 99
    torch.save(data, tmp_path / CHECKPOINT)
    with pytest.raises(RecoveryError, match="format 99, this minions reads format 2"):
        load_checkpoint(tmp_path, "{}")


def test_full_disk_keeps_the_last_good_checkpoint(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, "r", "{}", _state(1))
    (tmp_path / (CHECKPOINT + ".tmp")).symlink_to("/dev/full")  # every write: ENOSPC
    with pytest.raises(RunDirectoryError, match=r"No space left on device.*last good "
                                                r"checkpoint.pt is intact.*--resume"):
        save_checkpoint(tmp_path, "r", "{}", _state(2))
    back = load_checkpoint(tmp_path, "{}")
    assert back is not None and back.round == 1


def test_unwritable_run_folder_and_old_config_are_refused_before_any_launch(
        tmp_path: Path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    result = deploy(tmp_path / "runs", "--runs-root", str(blocked / "runs"), "--max-rounds", "1")
    assert result.returncode == 2 and "cannot write the run folder" in result.stderr
    assert "Traceback" not in result.stderr
    run_dir = tmp_path / "runs" / "old"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"config_version": 0, "run": {},
                                                     "workload": {}, "backend": {}}))
    result = resume(run_dir)
    assert result.returncode == 2 and "config version 0" in result.stderr
    again = deploy(tmp_path / "runs", "--run-name", "old", "--max-rounds", "1")
    assert again.returncode == 2 and "already holds a run" in again.stderr
    assert "--resume" in again.stderr
    from minions.config import load_config
    toml = tmp_path / "new.toml"
    toml.write_text("config_version = 7\n")
    with pytest.raises(ConfigError, match="config version 7"):
        load_config(toml)


def test_ledger_recovery_bills_every_unclosed_launch(tmp_path: Path) -> None:
    path = tmp_path / "ledger.jsonl"
    ledger = Ledger(PRICES, path)
    now = time.time()
    res = Resources(1.0, 1.5)
    for iid, age in (("closed", 50.0), ("alive", 20.0), ("gone", 30.0), ("ancient", 5000.0)):
        ledger.opened(Handle(iid, "run", "actor", res, now - age))
    ledger.closed("closed", at=now - 40.0)
    with path.open("a") as fh:
        fh.write('{"instance_id": "torn", "ro')  # the driver died mid-write
    recovered = Ledger(PRICES, path)
    still_open = recovered.recover({"alive"}, max_life_s=100.0)
    assert still_open == ["alive"]
    lives = recovered.lives
    assert lives["closed"].cost == pytest.approx(PRICES.cost(res, 10.0))
    assert lives["gone"].stopped_at == pytest.approx(time.time(), abs=2.0)  # billed until now
    assert lives["ancient"].stopped_at == pytest.approx(now - 5000.0 + 100.0)  # its max life
    assert lives["alive"].stopped_at is None
