"""The budget enforced while rounds run: the measured bound, the watchdog, what it says.

The property test simulates rounds whose I_k comes from the trainer's rule with
the run's measured phase times, while real durations go up to the timeouts (a
call that measurements said was fast may hang to its deadline); the watchdog
and the launch gate do the same arithmetic as `minions.budget`. The real runs
use the local backend: real processes, real gRPC.
"""

from __future__ import annotations

import heapq
import json
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from minions import budget as budget_rules
from minions import jsonl
from minions.backend import Handle, PriceSheet, Resources
from minions.billing import Ledger, read_ledger
from minions.budget import BudgetWatchdog, Observed, OpenLife, affordable_actors
from minions.testing import kill_resume
from tests.conftest import run_instance_ids, runtime_pids
from tests.test_budget import prices_st, resources_st  # the same price and size space


@settings(max_examples=200, deadline=None)
@given(prices=prices_st, actor=resources_st, learner=resources_st,
       launch_timeout=st.floats(0.5, 20.0), call_timeout=st.floats(2.0, 30.0),
       retries=st.integers(0, 2), margin=st.floats(0.0, 5.0),
       tick=st.sampled_from([0.1, 0.25, 0.5]), factor=st.floats(1.0, 2.5),
       floor=st.floats(0.0, 2.0), scale=st.floats(1.0, 3.0), hang=st.booleans(),
       schedule=st.lists(st.integers(1, 10), min_size=1, max_size=4), data=st.data())
def test_the_watchdog_keeps_spend_within_the_budget(
        prices: PriceSheet, actor: Resources, learner: Resources, launch_timeout: float,
        call_timeout: float, retries: int, margin: float, tick: float, factor: float,
        floor: float, scale: float, hang: bool, schedule: list[int], data: st.DataObject) -> None:
    lookahead = margin + 2 * tick
    res = {"actor": actor, "learner": learner}
    # instances: [role, start, end]; end is when its bill ends (the stop included)
    instances: list[list[Any]] = []
    # earlier rounds measured fast phases: the bound starts from them
    fast = st.floats(0.0, 0.5)
    observed = Observed({r: data.draw(fast, label="launch seen") for r in res},
                        {r: data.draw(fast, label="call seen") for r in res})
    # a budget of a round or two priced from those measurements: a hang overruns it
    budget = scale * budget_rules.worst_case_round_cost(
        prices, [], actor, learner, schedule[0], 0, observed.limits(
            launch_timeout, call_timeout, retries, None, margin, factor, floor, 2 * tick))
    fired = False
    next_tick = tick

    def projection(t: float) -> float:
        total = 0.0
        for role, start, end in instances:
            if start > t:
                continue
            total += prices.cost(res[role], (end - start) if end <= t
                                 else (t - start) + lookahead)
        return total

    def fire(t: float) -> None:
        nonlocal fired
        fired = True
        for inst in instances:
            if inst[1] <= t < inst[2]:
                inst[2] = min(inst[2], t + data.draw(st.floats(0.0, margin), label="stop"))

    def ticks_until(t: float) -> None:
        nonlocal next_tick
        while not fired and next_tick <= t:
            if projection(next_tick) >= budget:
                fire(next_tick)
            next_tick += tick

    def draw_time(hi: float, label: str) -> float:
        """Up to the timeout, often all of it (a hang) or fast; with `hang`, all of it."""
        if hang:
            return hi
        return data.draw(st.one_of(st.just(hi), st.floats(0.0, min(hi, 0.5)),
                                   st.floats(0.0, hi)), label=label)

    now, rounds = 0.0, 0
    for wanted in schedule:
        if fired:
            break
        rounds += 1
        ticks_until(now)
        limits = observed.limits(launch_timeout, call_timeout, retries, None, margin,
                                 factor, floor, 2 * tick)
        left = budget - sum(prices.cost(res[r], min(e, now) - st_) for r, st_, e in instances)
        actors = affordable_actors(wanted, left, prices, [], actor, learner, 0, limits)
        if actors == 0:
            break
        # events: (time, order, role, slot, attempts left); actors first, then the learner
        events: list[tuple[float, int, str, int, int]] = [
            (now, slot, "actor", slot, retries) for slot in range(actors)]
        heapq.heapify(events)
        done: dict[str, float] = {}
        order = actors
        while events and not fired:
            t, _, role, slot, left_attempts = heapq.heappop(events)
            ticks_until(t)
            if fired:
                break
            if projection(t) + prices.cost(res[role], lookahead) >= budget:  # the gate
                fire(t)
                break
            launch = draw_time(launch_timeout, "launch")
            call = draw_time(call_timeout, "call")
            fails = left_attempts > 0 and data.draw(st.booleans(), label="fails")
            stop = data.draw(st.floats(0.0, margin), label="stop")
            end = t + launch + call
            instances.append([role, t, end + stop])
            observed.launch_s[role] = max(observed.launch_s.get(role, 0.0), launch)
            if fails:
                order += 1
                heapq.heappush(events, (end, order, role, slot, left_attempts - 1))
                continue
            observed.call_s[role] = max(observed.call_s.get(role, 0.0), call)
            done[f"{role}{slot}"] = end + stop
            if role == "actor" and len(done) == actors:
                order += 1
                heapq.heappush(events, (max(done.values()), order, "learner", 0, retries))
        now = max([now, *(e for _, _, e in instances)])
        ticks_until(now)
    event("watchdog fired" if fired else "ran within its bounds")
    event(f"{rounds} rounds")
    spent = sum(prices.cost(res[role], end - start) for role, start, end in instances)
    assert spent <= budget * (1 + 1e-9), "the watchdog let the run overspend"


class FakeLedgerRun:
    """A ledger with open instances, and a halt that closes them."""

    def __init__(self, prices: PriceSheet, lives: int, age: float) -> None:
        self.ledger = Ledger(prices)
        self.halted = 0
        for i in range(lives):
            self.ledger.opened(Handle(f"i{i}", "run", "actor", Resources(1.0, 0.0),
                                      requested_at=time.time() - age))

    def halt(self) -> int:
        lives = self.ledger.open_lives()
        for life in lives:
            self.ledger.closed(life.instance_id)
        self.halted += 1
        return len(lives)


def test_the_watchdog_fires_before_spend_plus_stopping_reaches_the_budget() -> None:
    prices = PriceSheet("flat", vcpu_second=0.001, gb_second=0.0)
    run = FakeLedgerRun(prices, lives=5, age=9.0)
    # billed by the second: spend 5 x 10 s = $0.05; stopping 5 x (10 s + 2 ticks) = $0.05
    watchdog = BudgetWatchdog(run.ledger, 0.1001, run.halt, {"actor": Resources(1.0, 0.0)},
                              terminate_margin_s=10.0, tick_s=0.25)
    watchdog.round = 3
    assert not watchdog.check()
    watchdog.budget = 0.1
    assert watchdog.check() and run.halted == 1
    assert watchdog.message.startswith("budget: stopped the run's 5 instances in round 3 when "
                                       "spend $0.0500 + stopping $0.0500 reached the budget")
    assert run.ledger.total() <= 0.1
    assert watchdog.check() and run.halted == 1  # once
    with pytest.raises(budget_rules.BudgetStop), watchdog.reserve("actor", 1):
        pass


def test_a_launch_that_could_not_be_stopped_within_the_budget_is_refused() -> None:
    # a 60 s minimum: one more launch commits $0.06, which stopping cannot get back
    prices = PriceSheet("minute", vcpu_second=0.001, gb_second=0.0, minimum_s=60.0)
    run = FakeLedgerRun(prices, lives=0, age=0.0)
    watchdog = BudgetWatchdog(run.ledger, 0.1, run.halt, {"actor": Resources(1.0, 0.0)})
    with watchdog.reserve("actor", 1):
        assert not watchdog.fired
    with pytest.raises(budget_rules.BudgetStop), watchdog.reserve("actor", 2):
        pass
    assert watchdog.fired and "with 2 actor launches" in watchdog.message


def test_measured_limits_replace_the_timeouts_per_role() -> None:
    observed = Observed({"actor": 1.0, "learner": 2.0}, {"actor": 0.3})
    limits = observed.limits(120.0, 60.0, 1, max_lifetime_s=7200.0)
    assert limits.launch("actor") == 2 * 1.0 + 5 and limits.launch("learner") == 2 * 2.0 + 5
    assert limits.call("actor") == pytest.approx(2 * 0.3 + 5)
    assert limits.call("learner") == 60.0  # not measured yet: the timeout
    assert limits.horizon_s == pytest.approx(2 * (7 + 5.6) + 2 * (9 + 60) + 10 + 0.5)
    assert "call 60 s (timeout)" in limits.describe()
    # never more than the timeouts, and never beyond the hard lifetime cap
    assert Observed({"actor": 500.0}).limits(120.0, 60.0, 0).launch("actor") == 120.0
    capped = Observed().limits(120.0, 60.0, 0, max_lifetime_s=100.0)
    one = Resources(1.0, 0.0)
    flat = PriceSheet("flat", vcpu_second=1.0, gb_second=0.0)
    assert capped.max_life_s == 120 + 100 + 10
    assert budget_rules.worst_case_round_cost(
        flat, [OpenLife(one, 200.0)], one, one, 1, 1, capped, warm_learners=1) == 30.0


# ---------------------------------------------------------------- real runs
SMALL = ("--env", "CartPole-v1", "--num-envs", "2", "--steps-per-env", "64", "--epochs", "1",
         "--target", "1e9")


def deploy(tmp_path: Path, name: str, *args: str) -> tuple[dict[str, Any], list[dict[str, Any]],
                                                          str]:
    result = kill_resume.deploy(tmp_path / "runs", "--backend", "local", "--run-name", name,
                                *SMALL, *args, timeout=120)
    run_dir = tmp_path / "runs" / name
    assert result.returncode in (0, 1), result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    metrics = jsonl.read(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").exists() \
        else []
    assert summary["cost"] <= summary["budget"]
    assert summary["cost"] == pytest.approx(
        sum(r["cost"] for r in read_ledger(run_dir / "ledger.jsonl")), rel=1e-9)
    assert runtime_pids(run_instance_ids(run_dir)) == []
    return summary, metrics, result.stdout


def test_a_five_cent_budget_runs_its_rounds(tmp_path: Path) -> None:
    summary, rows, _ = deploy(tmp_path, "five", "--actors", "2", "--max-rounds", "3",
                              "--budget", "0.05")
    assert summary["stop_reason"] == "round limit" and summary["rounds"] == 3
    assert len(rows) >= 2
    assert all(r["actors"] == r["actors_wanted"] == 2 and r["budget_cut_reason"] == ""
               for r in rows)


def test_a_cut_round_and_a_stop_say_why(tmp_path: Path) -> None:
    # round 1 (calls not measured yet: the 60 s call timeout) fits 2 of 4 actors;
    # round 2 is priced from the measured calls and runs all 4
    _, rows, _ = deploy(tmp_path, "cut", "--actors", "4", "--max-rounds", "2",
                        "--budget", "0.035")
    assert rows[0]["actors_wanted"] == 4 and 1 <= rows[0]["actors"] < 4
    assert "budget left $" in rows[0]["budget_cut_reason"]
    assert "call 60 s (timeout)" in rows[0]["budget_cut_reason"]
    assert rows[1]["actors"] == 4 and rows[1]["budget_cut_reason"] == ""
    summary, rows, stdout = deploy(tmp_path, "broke", "--actors", "2", "--max-rounds", "2",
                                   "--budget", "0.005")
    assert summary["stop_reason"] == "budget" and summary["rounds"] == 0 and rows == []
    assert summary["stop_detail"].startswith("budget: not starting round 1: budget left $")
    assert "not starting round 1" in stdout


@pytest.mark.alone  # $1 a vCPU-second: how far round 1 gets depends on the machine's speed
def test_the_watchdog_stops_a_hung_round_within_the_budget(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Round 1 measures fast calls; in round 2 the actors' calls hang (in the driver, so
    no call deadline ends them): the watchdog must stop the run before the budget."""
    from minions.client import FunctionClient
    from minions.config import load_config
    from minions.trainer import Trainer

    # a fast bound for a short test: the local backend stops within its 3 s grace
    monkeypatch.setattr(budget_rules, "TERMINATE_MARGIN_S", 3.0)
    monkeypatch.setattr(budget_rules, "MEASURED_FLOOR_S", 0.5)
    toml = tmp_path / "dear.toml"
    toml.write_text("[backend.local.prices]\nvcpu_hour = 3600.0\ngb_hour = 0.0\n")  # $1/vCPU-s
    config = load_config(toml, {
        "backend": "local", "actors": 2, "max_rounds": 3, "target": 1e9, "budget": 120.0,
        "runs_root": str(tmp_path / "runs"), "run_name": "hung", "progress": False,
        "launch_timeout_s": 15.0, "call_timeout_s": 3.0, "call_retries": 0,
        "tensorboard": False,
    }, {"env_id": "CartPole-v1", "num_envs": 2, "steps_per_env": 64, "epochs": 1})
    trainer = Trainer(config)
    original = FunctionClient.sample
    first_weights: list[str] = []

    def sample(self: FunctionClient, task: Any, *args: Any, **kwargs: Any) -> Any:
        # round 2 is told by its new weights, not by a call count: on a slow machine the
        # budget may cut round 1 to one actor
        first_weights[:] = first_weights or [task.weights_hash]
        if task.weights_hash != first_weights[0]:  # hang until the watchdog has fired
            deadline = time.monotonic() + 90
            while not (trainer.watchdog and trainer.watchdog.fired) \
                    and time.monotonic() < deadline:
                time.sleep(0.05)
        return original(self, task, *args, **kwargs)

    monkeypatch.setattr(FunctionClient, "sample", sample)
    summary = trainer.run()
    run_dir = tmp_path / "runs" / "hung"
    assert summary.stop_reason == "budget", summary
    assert summary.rounds == 1
    assert "stopped the run's" in summary.stop_detail and "in round 2" in summary.stop_detail
    records = read_ledger(run_dir / "ledger.jsonl")
    assert sum(r["cost"] for r in records) <= 120.0
    assert summary.cost <= 120.0
    assert runtime_pids(run_instance_ids(run_dir)) == []
