"""TensorBoard scalars: every round's metrics, read back with TensorBoard's own reader,
and a resumed run's curves going on as one."""

from __future__ import annotations

from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from minions import jsonl
from minions.config import load_config
from minions.tensorboard_log import SCALARS, TB_FOLDER
from minions.trainer import Trainer


def _config(root: Path, **run: object) -> object:
    return load_config(None, {"backend": "local", "actors": 1, "max_rounds": 2, "target": 1e9,
                              "runs_root": str(root), "run_name": "tb", "progress": False,
                              **run},
                       {"env_id": "CartPole-v1", "num_envs": 2, "steps_per_env": 128,
                        "epochs": 1})


def _scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    events = EventAccumulator(str(run_dir / TB_FOLDER), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)]
            for tag in events.Tags()["scalars"]}


def test_every_round_is_a_point_of_every_curve(tmp_path: Path) -> None:
    Trainer(_config(tmp_path / "runs")).run()  # type: ignore[arg-type]
    run_dir = tmp_path / "runs" / "tb"
    rows = jsonl.read(run_dir / "metrics.jsonl")
    curves = _scalars(run_dir)
    steps = [r["total_env_steps"] for r in rows]
    for tag, name in SCALARS:
        present = [r for r in rows if r[name] is not None]
        if not present:
            assert tag not in curves  # e.g. no evaluation ran: no curve of zeros
            continue
        assert [s for s, _ in curves[tag]] == [r["total_env_steps"] for r in present], tag
        assert [v for _, v in curves[tag]] == pytest.approx([float(r[name]) for r in present],
                                                            rel=1e-6), tag
    assert [s for s, _ in curves["cost/total"]] == steps
    assert {"train/reward_mean", "loss/kl", "loss/entropy", "loss/explained_variance",
            "run/actors", "time/round", "time/sample", "time/learn", "cost/round",
            "cost/budget_left", "train/env_steps"} <= set(curves)
    assert (run_dir / TB_FOLDER).stat().st_mode & 0o777 == 0o700


def test_a_resumed_run_continues_the_same_curves(tmp_path: Path) -> None:
    """Rounds 1-3 run, but the checkpoint is of round 2 (checkpoint_every 2), as when a
    driver is killed after round 3's metrics: the resume redoes round 3 and goes on to
    4, and TensorBoard shows each round once, with the values of the final metrics."""
    root = tmp_path / "runs"
    Trainer(_config(root, max_rounds=3, checkpoint_every=2)).run()  # type: ignore[arg-type]
    run_dir = root / "tb"
    first = {s for s, _ in _scalars(run_dir)["cost/total"]}
    assert len(first) == 3
    Trainer.resume(run_dir, {"max_rounds": 4, "checkpoint_every": 1}).run()
    rows = jsonl.read(run_dir / "metrics.jsonl")
    assert [r["round"] for r in rows] == [1, 2, 3, 4]
    curve = _scalars(run_dir)["cost/total"]
    assert curve == [(r["total_env_steps"], pytest.approx(r["total_cost"], rel=1e-6))
                     for r in rows]


def test_no_tensorboard_writes_no_folder(tmp_path: Path) -> None:
    Trainer(_config(tmp_path / "runs", tensorboard=False, max_rounds=1)).run()  # type: ignore[arg-type]
    assert not (tmp_path / "runs" / "tb" / TB_FOLDER).exists()
