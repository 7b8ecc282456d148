"""The trace-driven simulator: its fit, its gymnasium env, and scheduler training on it."""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from gymnasium.utils.env_checker import check_env

from minions.cli import main
from minions.config import load_config
from minions.errors import TraceError
from minions.scheduling import load_scheduler
from minions.scheduling.model import SchedulerModel, SchedulerNet, load_model
from minions.scheduling.platform import platform_for
from minions.scheduling.ppo import SchedulerPPO
from minions.scheduling.simulator import (
    SimEnv,
    SimSettings,
    WorkloadModel,
    simulate,
    terminal_bonus,
    theil_sen,
)
from minions.scheduling.traces import load_traces
from minions.scheduling.training import SimSource, train

ACTOR_RATE, LEARNER_RATE = 1e-5, 3e-5
LO, HI = 10.0, 510.0
COEF = (-9.0, 0.8, 0.5)   # z = c + a log S + b log k


def true_reward(samples: float, k: int) -> float:
    c, a, b = COEF
    return LO + (HI - LO) / (1 + math.exp(-(c + a * math.log(samples) + b * math.log(k))))


def write_run(folder: Path, actors: int, rounds: int,
              reward: Callable[[float, int], float] = true_reward) -> None:
    """A synthetic recorded run with known timings (0.1 + 0.05 n per part) and rewards."""
    folder.mkdir(parents=True)
    rows, total = [], 0
    for k in range(1, rounds + 1):
        total += 1000 * actors
        part = 0.1 + 0.05 * actors
        launch = 0.5 + 0.25 * actors if k == 1 else 0.0
        rows.append({
            "round": k, "actors": actors, "new_actors": actors if k == 1 else 0,
            "reward_mean": reward(total, k), "learner_loss": 1.0 / k, "kl": 0.01 * k,
            "learner_time": part, "actor_time_mean": part, "actor_time_max": part,
            "round_time": launch + 2 * part + 0.01, "launch_time": launch,
            "env_steps": 1000 * actors, "total_env_steps": total, "round_cost": 0.0})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text(json.dumps({
        "run_id": folder.name, "target": 475.0, "stop_reason": "round limit",
        "wall_seconds": 10.0, "cost": 0.01}))
    (folder / "config.json").write_text(json.dumps({
        "run": {"max_actors": 8}, "workload": {"env_id": "Toy-v0"}}))
    (folder / "ledger.jsonl").write_text(
        json.dumps({"role": "actor", "cost": ACTOR_RATE * 10, "billed_seconds": 10}) + "\n"
        + json.dumps({"role": "learner", "cost": LEARNER_RATE * 10, "billed_seconds": 10})
        + "\n")


@pytest.fixture
def toy_traces(tmp_path: Path) -> Path:
    for n in (1, 2, 4, 8):
        write_run(tmp_path / "traces" / f"toy-a{n}", n, 12)
    return tmp_path / "traces"


def test_fit_recovers_known_timings_rewards_and_prices(toy_traces: Path) -> None:
    m = WorkloadModel.fit(load_traces(toy_traces))
    assert m.env_id == "Toy-v0" and m.counts == (1, 2, 4, 8)
    for line in (m.actor_time_max, m.learner_time, m.actor_time_mean):
        assert line == pytest.approx((0.1, 0.05), abs=1e-9)
    assert m.rest_time == pytest.approx((0.01, 0.0), abs=1e-9)
    assert m.cold_start == pytest.approx((0.5, 0.25), abs=1e-9)
    assert m.time_sigma == pytest.approx(0.0, abs=1e-9)
    assert m.steps_per_actor == 1000
    assert (m.actor_rate, m.learner_rate) == pytest.approx((ACTOR_RATE, LEARNER_RATE))
    # the logistic curve through the recorded rewards predicts them back
    for samples, k in ((2000, 2), (16000, 4), (48000, 6)):
        assert m.reward(samples, k, 0.0) == pytest.approx(true_reward(samples, k), rel=0.05)
    assert m.round_time(4, launched=0) == pytest.approx((2 * 0.3 + 0.01, 0.3, 0.3))
    assert m.round_time(4, launched=2)[0] == pytest.approx(2 * 0.3 + 0.01 + 0.5 + 0.5)


def test_more_samples_never_lower_the_fitted_reward(tmp_path: Path) -> None:
    """Runs whose larger batches did slightly worse per round (noise in real runs) must
    not teach the simulator that extra actors cost reward: extrapolated to 32 actors
    from 1 to 8, that slope would make Max look far slower than it is."""
    def worse_with_samples(samples: float, k: int) -> float:
        return LO + (HI - LO) / (1 + math.exp(-(-2.0 - 0.3 * math.log(samples)
                                                 + 1.5 * math.log(k) + 2.5)))
    for n in (1, 2, 4, 8):
        write_run(tmp_path / f"toy-a{n}", n, 12, worse_with_samples)
    m = WorkloadModel.fit(load_traces(tmp_path))
    assert m.reward_coef[1] == 0.0   # the samples term is dropped, not fitted negative
    for k in (2.0, 5.0, 10.0):
        rewards = [m.reward(n * 1000 * k, k, 0.0) for n in (1, 8, 32)]
        assert rewards == sorted(rewards)
    # the effective rounds still rise with the rounds
    assert m.reward(8000 * 10, 10, 0.0) > m.reward(8000 * 2, 2, 0.0)


def test_theil_sen_ignores_a_stalled_round() -> None:
    x = np.array([1, 1, 2, 2, 4, 4, 8, 8], float)
    y = 0.1 + 0.05 * x
    y[3] = 9.0   # another process stalled one round
    assert theil_sen(x, y) == pytest.approx((0.1, 0.05), abs=1e-9)


def test_a_cloud_vcpu_scales_the_whole_free_core_call() -> None:
    """Hopper's actor line has a negative intercept (contention's curvature on 2 cores):
    a vCPU twice as fast must halve the call on a free core, not the slope alone."""
    m = WorkloadModel.fit(load_traces(env_id="Hopper-v5"))
    assert m.actor_call[0] < 0 < m.actor_call[1]   # the case this guards
    free = [r.actor_time_max for t in load_traces(env_id="Hopper-v5") for r in t.rounds
            if r.new_actors == 0 and r.actors <= 2]
    assert m.free_actor_call() == pytest.approx(float(np.median(free)), rel=0.05)
    aci = platform_for("azure")
    assert aci is not None
    actor = {speed: m.round_time(8, 0, platform=aci.with_speed(speed))[2]
             for speed in (1.0, 2.0)}
    assert actor[2.0] == pytest.approx(actor[1.0] / 2, rel=1e-9)


def test_env_passes_the_gymnasium_checker() -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(env_id="CartPole-v1")),
                 SimSettings(max_actors=8))
    check_env(env, skip_render_check=True)
    assert env.action_space.n == 8


def test_episode_bills_held_instances_and_stops_at_the_target(toy_traces: Path) -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(toy_traces)),
                 SimSettings(max_actors=8, max_rounds=100, beta=0.5))
    env.reset(seed=1)
    rewards, done = [], False
    actions = iter([3, 0])   # 4 actors, then 1: the 3 others stay warm and billed; then 8
    while not done:
        _, r, done, _, info = env.step(next(actions, 7))
        rewards.append(r)
    first, second = env.history[0], env.history[1]
    assert first.round_cost == pytest.approx((4 * ACTOR_RATE + LEARNER_RATE) * first.round_time)
    assert second.round_cost == pytest.approx((4 * ACTOR_RATE + LEARNER_RATE)
                                              * second.round_time)
    assert rewards[0] == pytest.approx(-0.5 * first.round_time)
    assert info["reached"] and env.history[-1].reward >= 475.0
    assert info["cost"] == pytest.approx(sum(h.round_cost for h in env.history))


def test_failure_gets_the_paper_terminal_term(toy_traces: Path) -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(toy_traces)),
                 SimSettings(max_actors=8, max_rounds=2, beta=0.1))
    env.reset(seed=0)
    env.step(0)
    _, r, done, _, info = env.step(0)
    assert done and info["stop_reason"] == "round limit"
    best = max(h.reward for h in env.history)
    assert r == pytest.approx(-0.1 * env.history[-1].round_time + (best - 475.0))
    assert terminal_bonus(True, 0.0, 480.0, 475.0) == 0.0
    assert terminal_bonus(True, -0.01, 480.0, 475.0) == 0.0   # over budget: no bonus above 0
    assert terminal_bonus(False, 1.0, 100.0, 475.0) == -375.0


def test_a_tiny_budget_stops_the_episode(toy_traces: Path) -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(toy_traces)),
                 SimSettings(max_actors=8, budget=1e-6))
    env.reset(seed=0)
    _, r, done, _, info = env.step(7)
    assert done and info["stop_reason"] == "budget" and env.k == 0 and r < 0


def test_shipped_traces_more_actors_fewer_rounds() -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(env_id="CartPole-v1")),
                 SimSettings(max_actors=8))
    rounds = {}
    for n in (1, 8):
        run = load_config(None, {"max_actors": "8", "actors": str(n)}).run
        results = [simulate(env, load_scheduler("fixed", run), seed) for seed in range(30)]
        assert all(1 <= h.actors <= 8 for r in results for h in r.history)
        rounds[n] = np.mean([r.rounds for r in results])
    assert rounds[8] < rounds[1]


def test_simulated_runs_reach_the_target_when_the_recorded_runs_did() -> None:
    """The reward curve is picked for the round at which runs reach the target, the
    figure a forecast is about. On the shipped CartPole runs, picking it by the reward
    error alone made 4 actors take a median 12 simulated rounds where the recorded runs
    took 5 or 6 (2.4x); now 8. Closer is out of a curve's reach: the default preset was
    tuned for 4 actors, which take fewer rounds than 8 here, and the curve's progress
    per round rises with the batch."""
    traces = load_traces(env_id="CartPole-v1")
    model = WorkloadModel.fit(traces)
    env = SimEnv(model, SimSettings(max_actors=8))
    for n in (1, 2, 4, 8):
        real = statistics.median(
            next(r.round for r in t.rounds if r.reward is not None and r.reward >= model.target)
            for t in traces if t.rounds[0].actors == n)
        run = load_config(None, {"max_actors": "8", "actors": str(n)}).run
        simulated = statistics.median(
            simulate(env, load_scheduler("fixed", run), seed).rounds for seed in range(30))
        assert abs(math.log(simulated / real)) <= math.log(1.7), (n, simulated, real)


def test_trace_errors_say_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(TraceError, match="does not exist"):
        load_traces(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TraceError, match="minions deploy"):
        load_traces(tmp_path / "empty")


def test_training_writes_best_last_and_the_curve(tmp_path: Path) -> None:
    env = SimEnv(WorkloadModel.fit(load_traces(env_id="CartPole-v1")),
                 SimSettings(max_actors=8))
    agent = SchedulerPPO(SchedulerModel(SchedulerNet(8), task="CartPole-v1", beta=0.1))
    before = [p.detach().clone() for p in agent.model.net.parameters()]
    report = train(SimSource(env), agent, 6, tmp_path, episodes_per_update=3, eval_episodes=2)
    lines = [json.loads(x) for x in (tmp_path / "curve.jsonl").read_text().splitlines()]
    assert [x["episode"] for x in lines] == list(range(6))
    assert set(lines[0]) >= {"return", "cost", "time", "rounds", "reached"}
    assert report.best_path.is_file() and report.last_path.is_file()
    last = load_model(report.last_path, 8)
    assert last.history[-1]["episodes"] == 6 and last.history[-1]["source"] == "sim"
    assert any(not torch.equal(a, b) for a, b in zip(before, last.net.parameters(), strict=True))


def test_cli_trains_and_fine_tunes_from_another_model(tmp_path: Path) -> None:
    runner = CliRunner()
    first = runner.invoke(main, ["scheduler", "train", "--episodes", "4", "--eval-episodes",
                                 "1", "--out", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    tuned = runner.invoke(main, ["scheduler", "train", "--episodes", "2", "--eval-episodes",
                                 "1", "--init", str(tmp_path / "a" / "best.pt"),
                                 "--out", str(tmp_path / "b")])
    assert tuned.exit_code == 0, tuned.output
    history = load_model(tmp_path / "b" / "last.pt").history
    assert history[-1]["init"] == str(tmp_path / "a" / "best.pt")
    wrong = runner.invoke(main, ["scheduler", "train", "--episodes", "1", "--max-actors", "4",
                                 "--init", str(tmp_path / "a" / "best.pt"),
                                 "--out", str(tmp_path / "c")])
    assert wrong.exit_code == 2 and "I_max = 8" in wrong.output
