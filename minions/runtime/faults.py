"""Fault injection for tests and benches: off unless MINIONS_FAULTS is set.

MINIONS_FAULTS is a JSON object; every key is optional:

    {"launch_failure": 0.1,    # probability the runtime exits before serving
     "cold_start_s": 2.0,      # extra seconds before it serves
     "crash": 0.05,            # probability a call kills the process mid-call
     "hang": 0.05,             # probability a call never answers
     "slow_factor": 3.0,       # calls take this many times longer ...
     "slow": 0.25,             # ... on this fraction of instances (default: all)
     "roles": ["actor"],       # which roles the call faults apply to (default: all)
     "nan_after": 1,           # Learn replies carry NaN weights after this many good ones
     "seed": 0}

`nan_after` stands for a learner whose update diverged without noticing (the
runtime's own check refuses that) or a reply corrupted on its way: the
driver must refuse the weights and stop the run with its checkpoint intact.

Draws come from a generator seeded by `seed` and the instance id, so a
fault run is repeatable.
"""

from __future__ import annotations

import json
import os
import random
import time
from dataclasses import dataclass, field

from minions.errors import ConfigError

KNOWN = {"launch_failure", "cold_start_s", "crash", "hang", "slow_factor", "slow", "roles",
         "nan_after", "seed"}


@dataclass
class FaultPlan:
    launch_failure: float = 0.0
    cold_start_s: float = 0.0
    crash: float = 0.0
    hang: float = 0.0
    slow_factor: float = 1.0
    slow: float = 1.0
    roles: list[str] = field(default_factory=lambda: ["actor", "learner", "any"])
    nan_after: int = -1
    """Learn replies carry NaN weights after this many answered normally (-1: never)."""
    seed: int = 0
    rng: random.Random = field(default_factory=random.Random, repr=False)
    is_slow: bool = True
    """Drawn once per instance from `slow`: whether slow_factor applies to it."""
    learns: int = field(default=0, repr=False)
    """Learn replies this instance has answered (counted for nan_after)."""

    @classmethod
    def from_env(cls, raw: str, instance_id: str) -> FaultPlan:
        if not raw:
            return cls()
        try:
            values = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ConfigError("MINIONS_FAULTS", f"is not JSON: {exc}") from exc
        if not isinstance(values, dict) or set(values) - KNOWN:
            raise ConfigError("MINIONS_FAULTS", f"must be an object with keys from {sorted(KNOWN)}")
        if not isinstance(values.get("nan_after", -1), int) or values.get("nan_after", -1) < -1:
            raise ConfigError("MINIONS_FAULTS", "nan_after must be an integer >= -1")
        plan = cls(**values)
        plan.rng = random.Random(f"{plan.seed}:{instance_id}")
        plan.is_slow = plan.rng.random() < plan.slow
        return plan

    @property
    def active(self) -> bool:
        return bool(self.launch_failure or self.cold_start_s or self.crash or self.hang
                    or self.slow_factor != 1.0 or self.nan_after >= 0)

    def at_start(self) -> None:
        if self.cold_start_s:
            time.sleep(self.cold_start_s)
        if self.rng.random() < self.launch_failure:
            os._exit(3)

    def draw_call(self, role: str) -> str | None:
        """The fault this call suffers: "crash", "hang" or None."""
        if role not in self.roles:
            return None
        draw = self.rng.random()
        if draw < self.crash:
            return "crash"
        if draw < self.crash + self.hang:
            return "hang"
        return None

    def poisons_learn(self, role: str = "learner") -> bool:
        """Whether this Learn reply is to carry NaN weights (counts the reply)."""
        if role not in self.roles or self.nan_after < 0:
            return False
        self.learns += 1
        return self.learns > self.nan_after

    def slow_down(self, role: str, seconds: float) -> None:
        if role in self.roles and self.slow_factor > 1.0 and self.is_slow:
            time.sleep((self.slow_factor - 1.0) * seconds)
