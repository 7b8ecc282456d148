"""The real `minions deploy` on the local backend: real processes, real gRPC."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from minions import jsonl
from minions.billing import read_ledger
from minions.testing import kill_resume
from tests.conftest import interrupt_with_ctrl_c, run_instance_ids, runtime_pids

DEPLOY = [*kill_resume.DEPLOY, "--backend", "local"]
METRIC_KEYS = {"round", "actors", "reward_mean", "learner_loss", "kl", "learner_time",
               "actor_time_mean", "actor_time_max", "round_time", "round_cost", "budget_left",
               "env_steps"}


def deploy(tmp_path: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return kill_resume.deploy(tmp_path / "runs", "--backend", "local", *args, timeout=timeout)


def metrics(run_dir: Path) -> list[dict]:
    return jsonl.read(run_dir / "metrics.jsonl")


@pytest.mark.slow
def test_cartpole_trains_to_the_target(tmp_path: Path) -> None:
    result = deploy(tmp_path, "--env", "CartPole-v1", "--run-name", "e2e", "--budget", "0.5")
    run_dir = tmp_path / "runs" / "e2e"
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = metrics(run_dir)
    assert summary["target_reached"] and summary["stop_reason"] == "target reached"
    assert rows[-1]["reward_mean"] >= 475.0
    assert set(rows[0]) >= METRIC_KEYS
    assert [r["round"] for r in rows] == list(range(1, len(rows) + 1))
    # the ledger is the bill: its lines add up to the reported cost
    records = read_ledger(run_dir / "ledger.jsonl")
    assert summary["cost"] == pytest.approx(sum(r["cost"] for r in records), rel=1e-9)
    assert summary["cost"] <= 0.5
    assert rows[-1]["total_cost"] <= summary["cost"]
    # warm reuse: after round 1 no actor is launched again (the run is shorter than the TTL)
    assert all(r["new_actors"] == 0 for r in rows[1:] if r["round_time"] < 30)
    assert "Azure Container Instances" in result.stdout
    assert (run_dir / "checkpoint.pt").exists()
    assert runtime_pids(run_instance_ids(run_dir)) == []


def test_hopper_runs_through_the_same_command(tmp_path: Path) -> None:
    result = deploy(tmp_path, "--env", "Hopper-v5", "--run-name", "hop", "--max-rounds", "2",
                    "--actors", "2", "--num-envs", "2", "--steps-per-env", "64", "--epochs", "1")
    run_dir = tmp_path / "runs" / "hop"
    assert result.returncode == 1, result.stderr[-3000:]   # ran, but did not reach the target
    rows = metrics(run_dir)
    assert len(rows) == 2 and rows[0]["env_steps"] == 2 * 2 * 64
    assert json.loads((run_dir / "summary.json").read_text())["stop_reason"] == "round limit"
    assert runtime_pids(run_instance_ids(run_dir)) == []


def test_ctrl_c_leaves_no_runtime_process(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [*DEPLOY, "--runs-root", str(tmp_path / "runs"), "--run-name", "cc", "--target", "1e9",
         "--max-rounds", "1000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    run_dir = tmp_path / "runs" / "cc"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (
            (run_dir / "metrics.jsonl").exists() and metrics(run_dir)):
        time.sleep(0.2)
    ids = run_instance_ids(run_dir)
    assert ids and runtime_pids(ids), "the run should have live functions mid-round"
    err = interrupt_with_ctrl_c(proc)
    assert proc.returncode == 130, err[-2000:]
    assert runtime_pids(run_instance_ids(run_dir)) == []
    assert json.loads((run_dir / "summary.json").read_text())["stop_reason"] == "interrupted"
    assert not list((run_dir / "instances").glob("*.json"))


def test_gc_removes_the_instances_a_killed_driver_left(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [*DEPLOY, "--runs-root", str(tmp_path / "runs"), "--run-name", "killed",
         "--target", "1e9", "--max-rounds", "1000"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    run_dir = tmp_path / "runs" / "killed"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (
            (run_dir / "metrics.jsonl").exists() and metrics(run_dir)):
        time.sleep(0.2)
    proc.kill()                                   # SIGKILL: no cleanup runs in the driver
    proc.wait(timeout=30)
    ids = run_instance_ids(run_dir)
    assert runtime_pids(ids), "a killed driver leaves its warm functions behind"
    gc = subprocess.run([sys.executable, "-m", "minions.cli", "gc", "--backend", "local",
                         "--all", "--runs-root", str(tmp_path / "runs")],
                        capture_output=True, text=True, timeout=60)
    assert gc.returncode == 0, gc.stderr
    assert "removed" in gc.stdout
    assert runtime_pids(ids) == []


def test_budget_is_never_exceeded_and_stops_the_run(tmp_path: Path) -> None:
    """A run whose seconds are dear (a price sheet override: $400 a vCPU-hour) spends its
    budget in a few rounds: it stops by budget, before a round or by the watchdog, and
    never spends more."""
    config = tmp_path / "dear.toml"
    config.write_text("[backend.local.prices]\nvcpu_hour = 400.0\ngb_hour = 0.0\n")
    # round 1's bound (from the timeouts) is about $19 and a measured round's about $16, so
    # the run spends a few dollars, a few seconds, and stops before a round it cannot pay
    budget = 20.0
    result = deploy(tmp_path, "--config", str(config), "--run-name", "money", "--actors", "2",
                    "--target", "1e9", "--max-rounds", "1000", "--budget", f"{budget}",
                    "--launch-timeout-s", "10", "--call-timeout-s", "6", "--call-retries", "0",
                    "--steps-per-env", "64", "--num-envs", "2", "--epochs", "1")
    run_dir = tmp_path / "runs" / "money"
    assert result.returncode == 1, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stop_reason"] == "budget", summary
    assert summary["stop_detail"].startswith("budget:"), summary
    assert 1 <= summary["rounds"] < 1000
    assert summary["cost"] <= budget
    assert summary["cost"] == pytest.approx(
        sum(r["cost"] for r in read_ledger(run_dir / "ledger.jsonl")), rel=1e-9)
    assert runtime_pids(run_instance_ids(run_dir)) == []


def test_crashed_and_hung_functions_are_retried_with_nothing_lost(tmp_path: Path) -> None:
    config = tmp_path / "faults.toml"
    config.write_text("[backend.local.faults]\ncrash = 0.15\nhang = 0.05\nseed = 7\n")
    actors, envs, steps, rounds = 3, 2, 64, 6
    result = deploy(tmp_path, "--config", str(config), "--run-name", "faults",
                    "--actors", str(actors), "--num-envs", str(envs),
                    "--steps-per-env", str(steps), "--epochs", "1", "--target", "1e9",
                    "--max-rounds", str(rounds), "--call-timeout-s", "5",
                    "--call-retries", "8", "--launch-timeout-s", "60", "--budget", "5")
    run_dir = tmp_path / "runs" / "faults"
    assert result.returncode == 1, result.stderr[-3000:]     # ran all rounds, no target
    rows = metrics(run_dir)
    assert [r["round"] for r in rows] == list(range(1, rounds + 1))
    # every round used exactly one whole rollout per actor: none lost, none twice
    assert all(r["env_steps"] == actors * envs * steps for r in rows)
    assert sum(r["failed_calls"] for r in rows) > 0, "the plan should have injected faults"
    records = read_ledger(run_dir / "ledger.jsonl")
    assert len(records) > actors + 1                       # crashed instances were replaced
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["cost"] == pytest.approx(sum(r["cost"] for r in records), rel=1e-9)
    assert runtime_pids(run_instance_ids(run_dir)) == []


def test_the_run_token_and_tls_key_reach_no_file_of_the_run(tmp_path: Path) -> None:
    from minions.config import load_config
    from minions.trainer import Trainer

    config = load_config(None, {"runs_root": str(tmp_path / "runs"), "run_name": "secret",
                                "max_rounds": "2", "actors": "2", "progress": "false",
                                "tls": "true"},
                         {"num_envs": "2", "steps_per_env": "32", "epochs": "1"})
    trainer = Trainer(config)
    summary = trainer.run()
    assert summary.rounds == 2
    assert summary.fixed_cluster_cost > 0
    files = [p for p in (tmp_path / "runs" / "secret").rglob("*") if p.is_file()]
    assert {"metrics.jsonl", "ledger.jsonl", "checkpoint.pt", "summary.json"} <= \
        {p.name for p in files}
    assert any(p.suffix == ".log" for p in files)
    assert trainer.certificate is not None  # every call of this run went over TLS
    key = trainer.certificate.key_pem.strip().splitlines()[1]  # a line of the key's body
    for secret in (trainer.token.encode(), key):
        assert [p.name for p in files if secret in p.read_bytes()] == []


def test_a_failed_launch_is_retried_on_new_instances(tmp_path: Path) -> None:
    from dataclasses import replace

    from minions.backend import LaunchSpec
    from minions.config import load_config
    from minions.trainer import Trainer

    class FirstActorDiesAtStart(Trainer):
        broken = 1

        def _spec(self, role: str) -> LaunchSpec:
            spec = super()._spec(role)
            if role == "actor" and self.broken:
                self.broken -= 1      # this runtime refuses its settings and exits
                return replace(spec, environment={**spec.environment,
                                                  "MINIONS_MAX_LIFETIME_S": "never"})
            return spec

    config = load_config(None, {"runs_root": str(tmp_path), "run_name": "relaunch",
                                "max_rounds": "2", "actors": "2", "progress": "false",
                                "call_retries": "1"},
                         {"num_envs": "2", "steps_per_env": "32", "epochs": "1"})
    summary = FirstActorDiesAtStart(config).run()
    rows = metrics(tmp_path / "relaunch")
    assert summary.rounds == 2 and summary.stop_reason == "round limit"
    assert rows[0]["failed_calls"] == 1 and rows[1]["failed_calls"] == 0
    assert all(r["env_steps"] == 2 * 2 * 32 for r in rows)
    assert runtime_pids(run_instance_ids(tmp_path / "relaunch")) == []


def test_round_deadline_cancels_a_straggler_once_the_quorum_is_in(tmp_path: Path) -> None:
    config = tmp_path / "straggler.toml"
    config.write_text('[backend.local.faults]\ninstances = 1\nslow_factor = 5000.0\n'
                      'roles = ["actor"]\n')
    actors, envs, steps = 3, 2, 64
    result = deploy(tmp_path, "--config", str(config), "--run-name", "quorum",
                    "--actors", str(actors), "--num-envs", str(envs),
                    "--steps-per-env", str(steps), "--epochs", "1", "--target", "1e9",
                    "--max-rounds", "2", "--round-deadline-s", "2", "--quorum", "0.6")
    run_dir = tmp_path / "runs" / "quorum"
    assert result.returncode == 1, result.stderr[-3000:]
    first, second = metrics(run_dir)
    # round 1: the one slow actor (5000x: tens of seconds even for a ~5 ms sample) is
    # cancelled; the two whole rollouts that arrived are used
    assert first["stragglers_cancelled"] == 1
    assert first["env_steps"] == (actors - 1) * envs * steps
    assert first["actor_time_max"] < 30.0, "the round did not wait for the straggler"
    # round 2: the straggler was terminated, its replacement is healthy
    assert second["stragglers_cancelled"] == 0 and second["env_steps"] == actors * envs * steps
    records = read_ledger(run_dir / "ledger.jsonl")
    assert len(records) == actors + 2          # 3 actors + 1 replacement + the learner
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["cost"] == pytest.approx(sum(r["cost"] for r in records), rel=1e-9)
    assert runtime_pids(run_instance_ids(run_dir)) == []


def test_predictive_prewarm_starts_next_rounds_actors_during_learning(tmp_path: Path) -> None:
    result = deploy(tmp_path, "--run-name", "pre", "--scheduler", "increase", "--actors", "1",
                    "--schedule-step", "1", "--schedule-every", "1", "--max-actors", "4",
                    "--max-rounds", "3", "--steps-per-env", "64", "--epochs", "1",
                    "--target", "1e9", "--prewarm")
    run_dir = tmp_path / "runs" / "pre"
    assert result.returncode == 1, result.stderr[-3000:]
    rows = metrics(run_dir)
    assert [r["actors"] for r in rows] == [1, 2, 3]
    # rounds 2 and 3 found their extra actor already started during the last learner phase
    assert [r["new_actors"] for r in rows] == [1, 0, 0]
    assert len(read_ledger(run_dir / "ledger.jsonl")) == 3 + 1   # 3 actors and one learner
    assert runtime_pids(run_instance_ids(run_dir)) == []
