"""The built-in schedulers' options: the `[scheduler.NAME]` tables they read.

Kept apart from the schedulers (and from torch, which the learned one needs)
so that `minions deploy --help` can list them without importing a model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from minions.config import opt, positive


@dataclass(frozen=True)
class StepOptions:
    """`[scheduler.increase]` and `[scheduler.decrease]` (Fig. 2 of the paper)."""

    step: int = opt(10, "actors added or removed at each change", positive)
    every: int = opt(10, "rounds between changes", positive)


@dataclass(frozen=True)
class AdaptOptions:
    """`[scheduler.adapt]`."""

    window: int = opt(5, "rounds of reward averaged (the paper's n)", positive)


@dataclass(frozen=True)
class LearnedOptions:
    """`[scheduler.minions]`: the learned scheduler."""

    model: str | None = opt(
        None, "the model file (best.pt of `minions scheduler train`)",
        lambda v: None if Path(v).is_file() else
        "does not exist (train one with `minions scheduler train`, or give a model file's path)")
    sample: bool = opt(False, "sample I_k from the policy instead of taking the most likely "
                              "count")


BUILTIN_OPTIONS: dict[str, type[Any]] = {
    "increase": StepOptions, "decrease": StepOptions, "adapt": AdaptOptions,
    "minions": LearnedOptions,
}
"""The Options of the built-in schedulers that have some (the CLI's alias flags read
their help here; each scheduler class declares its own as `Options`)."""
