"""The learned scheduler: features, actions in range, the model file, and a real deploy."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from minions.config import load_config
from minions.errors import ConfigError
from minions.scheduling import RoundState, load_scheduler
from minions.scheduling.features import CLIP, N_FEATURES, FeatureScaling
from minions.scheduling.learned import LearnedScheduler
from minions.scheduling.model import VERSION, SchedulerModel, SchedulerNet, load_model, save_model

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
big = st.floats(min_value=1e-12, max_value=1e300, allow_nan=False, allow_infinity=False)


@st.composite
def states(draw: st.DrawFn, max_actors: int = 8) -> RoundState:
    return RoundState(
        round=draw(st.integers(0, 10_000)), loss=draw(floats), reward=draw(floats),
        kl=draw(floats), learner_time=draw(floats), actor_time_mean=draw(floats),
        round_time=draw(floats), budget_left=draw(floats), max_actors=max_actors)


def model_file(tmp_path: Path, max_actors: int = 8, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    path = tmp_path / f"model-{max_actors}.pt"
    save_model(SchedulerModel(SchedulerNet(max_actors), task="CartPole-v1", beta=0.1), path)
    return path


def learned(path: Path, sample: bool = False, **run: str) -> LearnedScheduler:
    config = load_config(None, {"scheduler": "minions", "max_actors": "8", **run}, {},
                         {"model": str(path), "sample": str(sample).lower()})
    scheduler = load_scheduler("minions", config.run, 475.0, config.scheduler_options)
    assert isinstance(scheduler, LearnedScheduler)
    return scheduler


@settings(max_examples=300, deadline=None)
@given(state=states(), budget=big, max_rounds=st.integers(1, 10**9),
       target=st.one_of(st.none(), floats))
def test_features_are_finite_and_bounded(state: RoundState, budget: float, max_rounds: int,
                                         target: float | None) -> None:
    vec = FeatureScaling().vector(state, max_rounds, budget, target)
    assert vec.dtype == np.float32 and vec.shape == (N_FEATURES,)
    assert np.isfinite(vec).all() and (np.abs(vec) <= CLIP).all()


def test_features_mean_what_they_say() -> None:
    state = RoundState(5, 0.0, 237.5, 0.01, 1.0, 0.5, 2.0, 0.25, 8)
    vec = FeatureScaling().vector(state, max_rounds=10, budget=1.0, target=475.0)
    assert vec[0] == pytest.approx(0.5)            # round 5 of 10
    assert vec[2] == pytest.approx(0.5)            # half the target
    assert vec[3] == pytest.approx(math.log(2))    # KL at the reference
    assert vec[6] == pytest.approx(math.log(3))    # log1p(2 s / 1 s)
    assert vec[7] == pytest.approx(0.25)           # a quarter of the budget left
    huge = RoundState(5, 0.0, 237.5, 0.01, 1.0, 0.5, 2.0, 1e308, 8)
    assert FeatureScaling().vector(huge, 10, 1e308, 475.0)[7] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return model_file(tmp_path_factory.mktemp("model"))


@settings(max_examples=200, deadline=None)
@given(state=states(), budget=big, sample=st.booleans())
def test_action_always_in_range(model_path: Path, state: RoundState, budget: float,
                                sample: bool) -> None:
    scheduler = learned(model_path, sample, budget=repr(budget))
    assert 1 <= scheduler.decide(state) <= 8


def test_action_in_range_for_every_head_even_an_extreme_one(tmp_path: Path) -> None:
    path = model_file(tmp_path)
    data = torch.load(path, weights_only=True)
    for index in (0, 7):   # a policy that always wants the smallest or the largest count
        bias = torch.full((8,), -1e6)
        bias[index] = 1e6
        data["policy"]["4.bias"] = bias
        torch.save(data, path)
        assert learned(path).decide(RoundState(3, 1, 50, 0.1, 1, 1, 2, 0.5, 8)) == index + 1
        cut = RoundState(3, 1, 50, 0.1, 1, 1, 2, 0.5, 3)   # a quota cut I_max to 3
        assert learned(path).decide(cut) == min(index + 1, 3)   # the model keeps 8 actions


def test_save_load_round_trip_keeps_weights_metadata_and_decisions(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = SchedulerModel(SchedulerNet(8), task="Hopper-v5", beta=0.3,
                           scaling=FeatureScaling(time_ref_s=2.0), cost_weight=5.0,
                           return_var=4.0, history=[{"source": "sim", "episodes": 12}])
    path = tmp_path / "m.pt"
    save_model(model, path)
    loaded = load_model(path, 8)
    assert (loaded.task, loaded.beta, loaded.cost_weight, loaded.return_var) == (
        "Hopper-v5", 0.3, 5.0, 4.0)
    assert loaded.scaling == FeatureScaling(time_ref_s=2.0)
    assert loaded.history == [{"source": "sim", "episodes": 12}]
    obs = torch.randn(16, N_FEATURES)
    assert torch.equal(model.net.policy(obs), loaded.net.policy(obs))
    assert torch.equal(model.net.value(obs), loaded.net.value(obs))
    raw = torch.load(path, weights_only=True)   # a plain dict: loads without running code
    assert raw["format"] == "minions-scheduler" and raw["version"] == VERSION


def test_refuses_another_i_max_an_unknown_version_and_a_foreign_file(tmp_path: Path) -> None:
    path = model_file(tmp_path, max_actors=8)
    with pytest.raises(ConfigError, match=r"I_max = 8.*max_actors = 32.*--max-actors 8"):
        load_scheduler("minions", load_config(None, {"max_actors": "32"}).run,
                       options={"model": str(path)})
    data = torch.load(path, weights_only=True)
    data["version"] = VERSION + 1
    torch.save(data, tmp_path / "future.pt")
    with pytest.raises(ConfigError, match="version"):
        load_model(tmp_path / "future.pt", 8)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "checkpoint.pt")
    with pytest.raises(ConfigError, match="not a scheduler model"):
        load_model(tmp_path / "checkpoint.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(ConfigError, match="not a scheduler model"):
        load_model(tmp_path / "text.pt")


def test_missing_model_is_a_config_error_naming_the_field_and_the_fix(tmp_path: Path) -> None:
    run = load_config(None, {"scheduler": "minions", "max_actors": "8"}).run
    with pytest.raises(ConfigError, match=r"scheduler\.minions\.model.*does not exist.*"
                                          r"scheduler train"):
        load_scheduler("minions", run, options={"model": str(tmp_path / "no.pt")})
    with pytest.raises(ConfigError, match=r"scheduler\.minions\.model.*required.*"
                                          r"--scheduler-option model=PATH"):
        load_scheduler("minions", run)


def test_greedy_is_deterministic_and_sampling_explores(model_path: Path) -> None:
    state = RoundState(2, 1.0, 40.0, 0.02, 0.3, 0.2, 0.6, 0.9, 8)
    greedy = learned(model_path)
    assert len({greedy.decide(state) for _ in range(20)}) == 1
    sampler = learned(model_path, sample=True)   # a fresh net is near uniform
    assert len({sampler.decide(state) for _ in range(200)}) > 4


@pytest.mark.slow
def test_deploy_with_a_model_trained_in_sim(tmp_path: Path) -> None:
    out = tmp_path / "sched"
    cli = [sys.executable, "-m", "minions.cli"]
    trained = subprocess.run(
        [*cli, "scheduler", "train", "--episodes", "4", "--eval-episodes", "2",
         "--max-actors", "2", "--out", str(out)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr[-3000:]
    run = subprocess.run(
        [*cli, "deploy", "--backend", "local", "--no-progress", "--scheduler", "minions",
         "--scheduler-model", str(out / "best.pt"), "--max-actors", "2", "--actors", "1",
         "--max-rounds", "2",
         "--num-envs", "2", "--steps-per-env", "128",
         "--runs-root", str(tmp_path / "runs"), "--run-name", "learned"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode in (0, 1), run.stderr[-3000:]
    run_dir = tmp_path / "runs" / "learned"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(1 <= r["actors"] <= 2 for r in rows)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == len(rows) and summary["cost"] <= 1.0


@pytest.mark.slow
def test_a_real_episode_gives_one_reward_per_round_and_the_terminal_term(tmp_path: Path) -> None:
    from minions.scheduling.ppo import SchedulerPPO
    from minions.scheduling.training import RealSource

    config = load_config(None, {"max_actors": "2", "actors": "1", "max_rounds": "2",
                                "runs_root": str(tmp_path / "runs"), "target": "1e9"},
                         {"num_envs": "2", "steps_per_env": "64", "epochs": "1"})
    agent = SchedulerPPO(SchedulerModel(SchedulerNet(2), task="CartPole-v1", beta=0.5))
    outcome = RealSource(config, beta=0.5).play(agent, seed=3)
    rows = [json.loads(line) for line in
            (tmp_path / "runs" / "sched-seed3" / "metrics.jsonl").read_text().splitlines()]
    assert outcome.rounds == len(rows) == 2 and not outcome.reached
    assert outcome.actors == [r["actors"] for r in rows]
    assert len(outcome.episode.actions) == len(outcome.episode.rewards) == 2
    assert outcome.episode.rewards[0] == pytest.approx(-0.5 * rows[0]["round_time"])
    best = max(r["reward_mean"] for r in rows if r["reward_mean"] is not None)
    assert outcome.episode.rewards[1] == pytest.approx(-0.5 * rows[1]["round_time"]
                                                       + best - 1e9)
