"""The paper's baseline schedules: fixed, max, increase / decrease (Fig. 2), adapt.

I_max is always the round state's (`state.max_actors`), which a backend quota
may have cut below the config's `max_actors`.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from minions.config import RunConfig
from minions.scheduling.base import RoundState, Scheduler
from minions.scheduling.options import AdaptOptions, StepOptions


class FixedScheduler(Scheduler):
    """The same number of actors every round (`--actors`)."""

    name = "fixed"

    def decide(self, state: RoundState) -> int:
        return self.clip(self.run.actors, state)


class MaxScheduler(Scheduler):
    """MinionsRL-Max: all I_max actors every round."""

    name = "max"

    def decide(self, state: RoundState) -> int:
        return self.clip(state.max_actors, state)


class IncreaseScheduler(Scheduler):
    """Start at `--actors`; add `step` actors every `every` rounds (Fig. 2;
    `[scheduler.increase]`)."""

    name = "increase"
    Options = StepOptions
    options: StepOptions
    direction = 1

    def decide(self, state: RoundState) -> int:
        changes = state.round // self.options.every  # state.round is the previous round
        return self.clip(self.run.actors + self.direction * changes * self.options.step, state)


class DecreaseScheduler(IncreaseScheduler):
    """Start at `--actors`; remove `step` actors every `every` rounds (Fig. 2;
    `[scheduler.decrease]`)."""

    name = "decrease"
    direction = -1


class AdaptScheduler(Scheduler):
    """MinionsRL-Adapt: I_k = clip(1, (Ĵ_k / J) * I_max, I_max).

    Ĵ_k is the mean reward of the last `window` rounds (`[scheduler.adapt]`,
    the paper's n = 5). Without a positive target there is nothing to adapt
    to, so it uses I_max.
    """

    name = "adapt"
    Options = AdaptOptions
    options: AdaptOptions

    def __init__(self, run: RunConfig, target: float | None = None,
                 options: AdaptOptions | None = None) -> None:
        super().__init__(run, target, options)
        self.rewards: deque[float] = deque(maxlen=self.options.window)

    def decide(self, state: RoundState) -> int:
        if state.round > 0:
            self.rewards.append(state.reward)
        if not self.target or self.target <= 0:
            return self.clip(state.max_actors, state)
        if not self.rewards:
            return 1
        mean = sum(self.rewards) / len(self.rewards)
        return self.clip(round(mean / self.target * state.max_actors), state)

    def state_dict(self) -> dict[str, Any]:
        return {"rewards": list(self.rewards)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rewards.clear()
        self.rewards.extend(float(r) for r in state.get("rewards", []))
