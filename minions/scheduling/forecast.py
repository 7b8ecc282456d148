"""Forecast a run's time and cost before it is launched, and say how well that works.

`forecast` plays a scheduler in the simulator many times (one seed each) on a
platform and summarises time, cost and rounds as a median with a 10-90%
interval. `leave_one_out` is the check behind it: each recorded run is
predicted by a model fitted on the others, replaying that run's own actor
counts, and compared with what really happened (its wall time and its bill).
`seed_spread` is the floor under any such check: how far each recorded run
is from the median of the other runs of its actor count, its seed's luck.
`minions plan` prints all three.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from minions.scheduling.base import RoundState, Scheduler
from minions.scheduling.simulator import SimEnv, SimResult, SimSettings, WorkloadModel, simulate
from minions.scheduling.traces import Trace


@dataclass(frozen=True)
class Spread:
    """The median and the 10th and 90th percentiles of a simulated quantity."""

    median: float
    p10: float
    p90: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread:
        if not values:
            return cls(math.nan, math.nan, math.nan)
        p10, median, p90 = np.percentile(np.asarray(values, float), [10, 50, 90])
        return cls(float(median), float(p10), float(p90))


@dataclass(frozen=True)
class Forecast:
    runs: int
    reached: float
    """Share of the simulated runs that reached the target."""
    time_s: Spread
    cost: Spread
    rounds: Spread
    actors: Spread
    """Mean actors per round of each simulated run."""
    stop_reasons: dict[str, int]


def forecast(env: SimEnv, make_scheduler: Callable[[], Scheduler], runs: int,
             seed: int = 0) -> Forecast:
    """`runs` simulated runs of a fresh scheduler each (seeds seed..seed+runs-1)."""
    results = [simulate(env, make_scheduler(), seed + i) for i in range(runs)]
    return summarise(results)


def summarise(results: list[SimResult]) -> Forecast:
    reasons: dict[str, int] = {}
    for r in results:
        reasons[r.stop_reason] = reasons.get(r.stop_reason, 0) + 1
    return Forecast(
        runs=len(results), reached=sum(r.reached for r in results) / max(1, len(results)),
        time_s=Spread.of([r.time for r in results]), cost=Spread.of([r.cost for r in results]),
        rounds=Spread.of([float(r.rounds) for r in results]),
        actors=Spread.of([float(np.mean([h.actors for h in r.history])) if r.history else 0.0
                          for r in results]),
        stop_reasons=reasons)


class Replay(Scheduler):
    """Plays a recorded run's actor counts, round by round (its last one after it ends)."""

    name = "replay"

    def __init__(self, actors: Sequence[int]) -> None:
        # no RunConfig: a replay only ever runs in the simulator
        self.actors = list(actors)

    def decide(self, state: RoundState) -> int:
        return self.clip(self.actors[min(state.round, len(self.actors) - 1)], state)


@dataclass(frozen=True)
class Check:
    """One recorded run against the simulator's prediction of it."""

    run_id: str
    actors: str
    """The run's actor counts (one number when fixed)."""
    real_time_s: float
    real_cost: float
    real_rounds: int
    predicted: Forecast
    same_rounds: Forecast
    """The prediction of exactly the run's rounds (no target): the timing and billing
    model alone, without the reward model's guess of when the target is reached."""

    @property
    def time_error(self) -> float:
        """Predicted median over real, minus 1 (+0.2: predicted 20% too long)."""
        return self.predicted.time_s.median / self.real_time_s - 1.0

    @property
    def cost_error(self) -> float:
        return self.predicted.cost.median / self.real_cost - 1.0 if self.real_cost else math.nan


def settings_of(trace: Trace, granularity_s: float = 0.0) -> SimSettings:
    """The stop rules `trace` ran under, billed in steps of `granularity_s`."""
    return SimSettings(max_actors=trace.max_actors, max_rounds=trace.max_rounds,
                       budget=trace.budget,
                       target=trace.target if trace.target is not None else math.inf,
                       granularity_s=granularity_s)


def check_run(model: WorkloadModel, trace: Trace, runs: int = 50,
              granularity_s: float = 1.0) -> Check:
    """Predict `trace` (replaying its actors) with `model`, fitted without it; billed per
    `granularity_s` as the local backend's ACI sheet bills (1 s)."""
    counts = [r.actors for r in trace.rounds]
    settings = settings_of(trace, granularity_s)
    predicted = forecast(SimEnv(model, settings), lambda: Replay(counts), runs)
    fixed = dataclasses.replace(settings, target=math.inf, max_rounds=len(trace.rounds),
                                budget=math.inf)
    same_rounds = forecast(SimEnv(model, fixed), lambda: Replay(counts), runs)
    shown = str(counts[0]) if len(set(counts)) == 1 else "..".join(
        str(c) for c in (min(counts), max(counts)))
    return Check(trace.run_id, shown, trace.wall_seconds, trace.cost, len(trace.rounds),
                 predicted, same_rounds)


def leave_one_out(traces: list[Trace], runs: int = 50) -> list[Check]:
    """Each trace predicted by a model fitted on all the others (none for a single trace)."""
    return [check_run(WorkloadModel.fit(traces[:i] + traces[i + 1:]), trace, runs)
            for i, trace in enumerate(traces) if len(traces) > 1]


@dataclass(frozen=True)
class SeedSpread:
    """How far the runs of one fixed actor count are from each other."""

    actors: int
    rounds: tuple[int, ...]
    """Each run's rounds, sorted."""
    worst_time_error: float
    """The largest (by size) error of predicting a run's wall time by the median of the
    other runs' at the same count: a predictor that has seen those very outcomes."""
    worst_cost_error: float | None
    """The same for the bill (None when the runs cost nothing)."""


def seed_spread(traces: list[Trace]) -> list[SeedSpread]:
    """For each actor count that 2 or more runs held fixed, the error of predicting each
    run by the median of its siblings. No model that knows only the actor count can
    promise less per run, so this is a floor under `leave_one_out`'s errors."""
    by_count: dict[int, list[Trace]] = {}
    for trace in traces:
        counts = {r.actors for r in trace.rounds}
        if len(counts) == 1:
            by_count.setdefault(counts.pop(), []).append(trace)
    out = []
    for n, runs in sorted(by_count.items()):
        if len(runs) < 2:
            continue
        time_errors, cost_errors = [], []
        for run in runs:
            others = [o for o in runs if o is not run]
            time_errors.append(statistics.median(o.wall_seconds for o in others)
                               / run.wall_seconds - 1)
            if run.cost > 0:
                cost_errors.append(statistics.median(o.cost for o in others) / run.cost - 1)
        out.append(SeedSpread(n, tuple(sorted(len(r.rounds) for r in runs)),
                              max(time_errors, key=abs),
                              max(cost_errors, key=abs) if cost_errors else None))
    return out
