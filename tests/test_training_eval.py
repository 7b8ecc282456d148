"""Evaluation during training (--eval-every, --stop-on) and the Python API."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import minions
from minions import jsonl
from minions.errors import ConfigError

SHORT = {"backend": "local", "actors": 1, "num_envs": 2, "steps_per_env": 128, "epochs": 1,
         "tensorboard": False}


def test_evaluations_are_logged_and_the_target_can_be_judged_on_them(tmp_path: Path) -> None:
    """With stop_on eval and a target every round's training reward passes, the run
    goes on until a round that evaluates (round 2 of eval_every 2), and stops there."""
    summary = minions.deploy(**SHORT, env="CartPole-v1", max_rounds=4, target=1.0,
                             eval_every=2, eval_episodes=3, stop_on="eval",
                             runs_root=str(tmp_path / "runs"), run_name="ev")
    rows = jsonl.read(Path(summary.run_dir) / "metrics.jsonl")
    assert rows[0]["reward_mean"] >= 1.0  # under stop_on train it would have stopped here
    assert [r["round"] for r in rows] == [1, 2]
    assert rows[0]["eval_reward_mean"] is None and rows[0]["eval_episodes"] == 0
    assert rows[1]["eval_episodes"] == 3 and rows[1]["eval_reward_mean"] >= 1.0
    assert rows[1]["eval_time"] > 0
    assert summary.target_reached and summary.stop_on == "eval"
    assert summary.final_eval_reward == rows[1]["eval_reward_mean"]
    written = json.loads((Path(summary.run_dir) / "summary.json").read_text())
    assert written["best_eval_reward"] == rows[1]["eval_reward_mean"]


def test_an_evaluation_matches_minions_eval_of_the_same_checkpoint(tmp_path: Path) -> None:
    """The driver evaluates the policy the next round starts from, which is what the
    round's checkpoint holds: the same seeds give the same returns."""
    summary = minions.deploy(**SHORT, env="CartPole-v1", max_rounds=1, target=1e9,
                             eval_every=1, eval_episodes=3, runs_root=str(tmp_path / "runs"),
                             run_name="same")
    [row] = jsonl.read(Path(summary.run_dir) / "metrics.jsonl")
    from minions.trainer import EVAL_SEED_OFFSET

    again = minions.evaluate(minions.load_policy(summary.run_dir), episodes=3,
                             seed=EVAL_SEED_OFFSET)
    assert again.mean == pytest.approx(row["eval_reward_mean"])


def test_stop_on_eval_needs_evaluations() -> None:
    with pytest.raises(ConfigError, match="eval_every"):
        minions.deploy(env="CartPole-v1", stop_on="eval")


def test_the_api_names_an_unknown_field() -> None:
    with pytest.raises(ConfigError, match=r"actorz.*known fields"):
        minions.deploy(actorz=3)


def test_importing_minions_imports_no_torch() -> None:
    out = subprocess.run([sys.executable, "-c", "import sys, minions; minions.deploy; "
                          "print('torch' in sys.modules)"], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_anneal_lr_decays_the_learning_rate_over_max_rounds(tmp_path: Path) -> None:
    summary = minions.deploy(**SHORT, env="CartPole-v1", max_rounds=4, target=1e9,
                             anneal_lr=True, lr=0.004, runs_root=str(tmp_path / "runs"),
                             run_name="anneal")
    rows = jsonl.read(Path(summary.run_dir) / "metrics.jsonl")
    assert [r["learning_rate"] for r in rows] == pytest.approx([0.004, 0.003, 0.002, 0.001])


def test_a_checkpoint_from_before_a_new_workload_field_still_resumes() -> None:
    from minions.config import WorkloadConfig
    from minions.recovery import _same_workload

    current = WorkloadConfig().to_json()
    saved = json.loads(current)
    del saved["anneal_lr"]  # written before the field existed: its default is meant
    assert _same_workload(json.dumps(saved, sort_keys=True), current)
    saved["learning_rate"] = 1.0
    assert not _same_workload(json.dumps(saved, sort_keys=True), current)


def test_the_driver_loads_torch_only_after_its_backend_is_open() -> None:
    """torch takes about a second to import: the local backend's fork server imports it
    meanwhile, so a run's first instances are ready sooner."""
    code = ("import sys\nfrom minions.config import load_config\nfrom minions.trainer import "
            "Trainer\nTrainer(load_config(None, {'backend': 'local'}, {}))\n"
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
