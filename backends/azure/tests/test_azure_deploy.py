"""The real `minions deploy --backend azure` and `minions gc` against the ARM emulator."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from arm_emulator import ArmEmulator

from minions.backend import Resources
from minions.billing import read_ledger
from minions_azure.prices import ACI_LINUX_EAST_US

CLI = [sys.executable, "-m", "minions.cli"]
# A one-vCPU learner runs one torch thread: on this shared 2-core machine a two-thread
# update spends most of its time spinning (seconds per update instead of a fraction).
ONE_THREAD = ["--learner-vcpus", "1"]


LEARNER_VCPU_HOUR = 0.081
"""The e2e run's learner price, from `[backend.azure.prices.learner]` (twice ACI's)."""


def write_config(emulator: ArmEmulator, path: Path, tables: str = "") -> Path:
    """The run's config file: `[backend.azure]` pointed at the emulator, then `tables`."""
    lines = ["[backend.azure]"]
    for key, value in emulator.options(doctor_probe=False).items():
        lines.append(f"{key} = {json.dumps(value)}")
    path.write_text("\n".join(lines) + "\n" + tables)
    return path


def deploy(emulator: ArmEmulator, tmp_path: Path, *args: str, tables: str = "",
           timeout: float = 300) -> subprocess.CompletedProcess[str]:
    config = write_config(emulator, tmp_path / "azure.toml", tables)
    return subprocess.run([*CLI, "deploy", "--backend", "azure", "--no-progress", "--config",
                           str(config), "--runs-root", str(tmp_path / "runs"), *ONE_THREAD,
                           *args],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path)


def metrics(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def run_files_without(run_dir: Path, secret: bytes) -> bool:
    return not [p for p in run_dir.rglob("*") if p.is_file() and secret in p.read_bytes()]


def secure_tokens(emulator: ArmEmulator) -> set[str]:
    """The run tokens the driver sent, read from the secure variables of its creates."""
    tokens = set()
    for body in emulator.bodies():
        for container in json.loads(body).get("properties", {}).get("containers", []):
            for var in container["properties"].get("environmentVariables", []):
                if var["name"] == "MINIONS_TOKEN":
                    tokens.add(var["secureValue"])
    return tokens


@pytest.mark.slow
def test_cartpole_trains_to_the_target_on_aci(emulator: ArmEmulator, tmp_path: Path) -> None:
    result = deploy(emulator, tmp_path, "--env", "CartPole-v1", "--run-name", "aci-e2e",
                    "--budget", "0.5", tables="[backend.azure.prices.learner]\n"
                                              f"vcpu_hour = {LEARNER_VCPU_HOUR}\n")
    run_dir = tmp_path / "runs" / "aci-e2e"
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["target_reached"] and summary["stop_reason"] == "target reached"
    assert metrics(run_dir)[-1]["reward_mean"] >= 475.0
    # the bill: actors priced by the ACI sheet, the learner by the core's override of it in
    # [backend.azure.prices.learner], and the lives add up to the total
    assert summary["price_sheet"] == (f"actors: {ACI_LINUX_EAST_US.name}; learners: "
                                      f"{ACI_LINUX_EAST_US.name}, prices from "
                                      "[backend.azure.prices.learner]")
    assert "Azure Container Instances" in result.stdout
    learner_sheet = replace(ACI_LINUX_EAST_US, vcpu_second=LEARNER_VCPU_HOUR / 3600)
    records = read_ledger(run_dir / "ledger.jsonl")
    assert {r["role"] for r in records} == {"actor", "learner"}
    for r in records:
        resources = Resources(**r["resources"])
        sheet = learner_sheet if r["role"] == "learner" else ACI_LINUX_EAST_US
        assert r["cost"] == pytest.approx(sheet.cost(resources, r["billed_seconds"]))
    assert summary["cost"] == pytest.approx(sum(r["cost"] for r in records), rel=1e-9)
    assert 0 < summary["cost"] <= 0.5
    # every group the run created was deleted, and its runtime is gone
    assert emulator.groups == {}
    assert not emulator.live_processes()
    created = {r.path.rsplit("/", 1)[1] for r in emulator.requests if r.method == "PUT"}
    assert {r["instance_id"] for r in records} <= created
    # the token went to the functions as a secure value only: not in logs or run files
    [token] = secure_tokens(emulator)
    assert token not in result.stdout and token not in result.stderr
    assert run_files_without(run_dir, token.encode())
    assert run_files_without(emulator.workdir, token.encode())   # the functions' own logs


def test_a_quota_error_stops_the_run_cleanly(emulator: ArmEmulator, tmp_path: Path) -> None:
    emulator.group_limit = 1
    result = deploy(emulator, tmp_path, "--run-name", "quota", "--actors", "2",
                    "--max-rounds", "3", "--launch-timeout-s", "60", "--call-retries", "0")
    run_dir = tmp_path / "runs" / "quota"
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "container group quota is used up" in result.stderr
    assert "Fix: delete leftovers (minions gc --backend azure --all)" in result.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stop_reason"].startswith("error:") and "quota" in summary["stop_reason"]
    assert emulator.groups == {}
    assert not emulator.wait_no_live_processes()


def test_gc_deletes_what_a_killed_driver_left(emulator: ArmEmulator, tmp_path: Path) -> None:
    config = write_config(emulator, tmp_path / "azure.toml")
    driver = subprocess.Popen(
        [*CLI, "deploy", "--backend", "azure", "--no-progress", "--config", str(config),
         "--runs-root", str(tmp_path / "runs"), *ONE_THREAD, "--run-name", "killed",
         "--target", "1e9",
         "--max-rounds", "1000", "--actors", "2", "--num-envs", "2", "--steps-per-env", "32",
         "--epochs", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    deadline = time.monotonic() + 120
    # mid-round: both actors and the learner serve (their runtimes bound their ports)
    while time.monotonic() < deadline and sum(
            r.port() is not None for r in list(emulator.group_runtimes.values())) < 3:
        time.sleep(0.2)
    driver.kill()                                 # SIGKILL: the driver cleans up nothing
    driver.wait(timeout=30)
    left = dict(emulator.groups)
    assert left and emulator.live_processes(), "a killed driver leaves its warm groups"
    env = {**os.environ, **emulator.environment()}
    dry = subprocess.run([*CLI, "gc", "--backend", "azure", "--all", "--dry-run"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert dry.returncode == 0, dry.stderr
    assert f"{len(left)} leftover instance(s) found" in dry.stdout
    # the real sweep reads the run's own [backend.azure] table, not the environment
    gc = subprocess.run([*CLI, "gc", "--backend", "azure", "--config", str(config),
                         "--run", "killed"], capture_output=True, text=True, timeout=60)
    assert gc.returncode == 0, gc.stderr
    assert f"{len(left)} leftover instance(s) removed" in gc.stdout
    assert all(g["name"] in gc.stdout for g in left.values())
    assert emulator.groups == {}
    assert not emulator.wait_no_live_processes()


def test_doctor_command_against_the_emulator(emulator: ArmEmulator, tmp_path: Path) -> None:
    config = write_config(emulator, tmp_path / "azure.toml")
    ok = subprocess.run([*CLI, "doctor", "--backend", "azure", "--config", str(config)],
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "5 of 5 checks passed" in ok.stdout
    env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_AZURE_")}
    bare = subprocess.run([*CLI, "doctor", "--backend", "azure"], capture_output=True,
                          text=True, timeout=60, env=env, cwd=tmp_path)
    assert bare.returncode == 1
    assert "FAIL option subscription_id" in bare.stdout
    assert "fix: set it in [backend.azure]" in bare.stdout
