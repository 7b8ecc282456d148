"""The scheduler interface and the round state every scheduler sees."""

from __future__ import annotations

import copy
import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from minions import plugins
from minions.config import RunConfig, plugin_options
from minions.errors import ConfigError, PluginNotFoundError


@dataclass(frozen=True)
class RoundState:
    """The paper's s_k = (k, L, R̄, D_KL, P^l, P̄^a, P, b), from the previous round.

    Round 1 sees zeros for what no round has measured yet; `budget_left` is
    always finite (the budget is a required, positive number).
    """

    round: int
    loss: float
    reward: float
    kl: float
    learner_time: float
    actor_time_mean: float
    round_time: float
    budget_left: float
    max_actors: int
    """I_max of this round: the config's, cut to what the backend's quotas allow. The
    only I_max a scheduler may use (`clip`), never `run.max_actors`."""


class Scheduler(ABC):
    """Picks I_k in [1, I_max] from the round state.

    `target` is the run's target reward J (None when the run has none).
    `options` is an instance of `Options`, built from the `[scheduler.NAME]`
    table by `load_scheduler` (its defaults when not given).
    """

    name: str = ""
    Options: ClassVar[type[Any] | None] = None
    """The dataclass of the `[scheduler.NAME]` table (fields made with
    `minions.config.opt`); None: the scheduler takes no options."""

    def __init__(self, run: RunConfig, target: float | None = None,
                 options: Any = None) -> None:
        self.run = run
        self.target = target
        if options is None:  # built directly, not by load_scheduler: the defaults
            options = scheduler_options(type(self), self.name or type(self).__name__, {})
        self.options: Any = options

    @abstractmethod
    def decide(self, state: RoundState) -> int: ...

    def forecast(self, state: RoundState) -> int:
        """The actors of the round after the one `state` precedes, guessed now (for
        pre-warming while the learner trains). The default runs `decide` on a copy
        with the round advanced, so the scheduler's own state is not touched."""
        return copy.deepcopy(self).decide(dataclasses.replace(state, round=state.round + 1))

    def state_dict(self) -> dict[str, Any]:
        """What the scheduler must remember across a resumed run (checkpointed each round)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:  # noqa: B027 (stateless default)
        """Restore `state_dict()` when a run is resumed."""

    @staticmethod
    def clip(actors: int, state: RoundState) -> int:
        """`actors` in [1, I_max of `state`]."""
        return max(1, min(state.max_actors, int(actors)))


def scheduler_options(cls: type[Scheduler], name: str, table: Mapping[str, Any]) -> Any:
    """`cls.Options` built from the `[scheduler.NAME]` table `table` (None when the
    scheduler takes no options, which refuses any table with keys)."""
    section = f"scheduler.{name}"
    if cls.Options is None:
        if table:
            raise ConfigError(section, f"sets {', '.join(sorted(table))}, but scheduler "
                              f"{name!r} takes no options",
                              f"remove the [{section}] table and its --scheduler-option flags")
        return None
    if not dataclasses.is_dataclass(cls.Options):
        raise PluginNotFoundError(f"scheduler {name!r} ({cls.__qualname__}) declares Options "
                                  f"{cls.Options!r}, which is not a dataclass; its "
                                  "distribution must declare a dataclass (or None)")
    return plugin_options(cls.Options, section, table)


def load_scheduler(name: str, run: RunConfig, target: float | None = None,
                   options: Mapping[str, Any] | None = None) -> Scheduler:
    """Scheduler plugin `name` with the `[scheduler.NAME]` table `options`
    (`Config.scheduler_options`), checked against the scheduler's Options."""
    cls = plugins.load(plugins.SCHEDULERS, name, Scheduler)
    return cls(run, target, scheduler_options(cls, name, options or {}))
