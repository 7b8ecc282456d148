"""The paper's learned scheduler (`--scheduler minions`): a PPO policy picks I_k.

Its options are `[scheduler.minions]`: `model` (the model file) and `sample`.
At deploy time it takes the most likely action (argmax) unless `sample`
(`--scheduler-sample`) asks it to sample. Its action is always in [1, I_max
of the round state]; the trainer then cuts it to what the budget allows.
"""

from __future__ import annotations

import numpy as np
import torch

from minions.config import RunConfig
from minions.errors import ConfigError
from minions.scheduling.base import RoundState, Scheduler
from minions.scheduling.model import SchedulerModel, load_model
from minions.scheduling.options import LearnedOptions


def observe(model: SchedulerModel, state: RoundState, run: RunConfig,
            target: float | None) -> np.ndarray:
    return model.scaling.vector(state, run.max_rounds, run.budget, target)


class LearnedScheduler(Scheduler):
    name = "minions"
    Options = LearnedOptions
    options: LearnedOptions

    def __init__(self, run: RunConfig, target: float | None = None,
                 options: LearnedOptions | None = None,
                 model: SchedulerModel | None = None) -> None:
        super().__init__(run, target, options)
        if model is None:
            if not self.options.model:
                raise ConfigError("scheduler.minions.model", "is required by --scheduler minions",
                                  "give --scheduler-option model=PATH (or --scheduler-model "
                                  "PATH), a best.pt written by `minions scheduler train`")
            # the model's actions are the config's I_max; a quota cut only clips them
            model = load_model(self.options.model, run.max_actors)
        elif model.max_actors != run.max_actors:
            raise ConfigError("run.max_actors", f"{run.max_actors} differs from the model's "
                              f"I_max ({model.max_actors})",
                              f"run with --max-actors {model.max_actors}")
        self.model = model
        self.sample = self.options.sample
        self.generator = torch.Generator().manual_seed(run.seed)

    def decide(self, state: RoundState) -> int:
        obs = torch.from_numpy(observe(self.model, state, self.run, self.target))
        with torch.no_grad():
            dist = self.model.net.distribution(obs)
            if self.sample:
                index = int(torch.multinomial(dist.probs, 1, generator=self.generator))
            else:
                index = int(torch.argmax(dist.logits))
        return self.clip(index + 1, state)
