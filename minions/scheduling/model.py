"""The learned scheduler's networks and its model file.

Networks as in the paper: a policy and a separate critic, each two fully
connected layers of 64 with tanh; the policy's head gives the logits of a
Categorical over I_k in [1, I_max] (action index a means I_k = a + 1).

A model file is one `torch.save` of a plain dict (tensors, numbers, strings,
lists), so it loads with `weights_only=True` and runs no code:
format, version, task, max_actors, beta, cost_weight, scaling, hidden,
policy and critic state dicts, the critic's return scale, and a history
(episodes trained, where, initialised from which model).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from minions.errors import ConfigError
from minions.scheduling.features import N_FEATURES, FeatureScaling
from minions.workload.policy import mlp

FORMAT = "minions-scheduler"
VERSION = 1
HIDDEN = (64, 64)


class SchedulerNet(nn.Module):
    """Policy logits over I_max actions and a state value, from separate networks."""

    def __init__(self, max_actors: int, hidden: tuple[int, ...] = HIDDEN) -> None:
        super().__init__()
        self.max_actors = max_actors
        # orthogonal init, the policy's head at gain 0.01: a near-uniform first policy
        self.policy = mlp(N_FEATURES, hidden, max_actors, out_gain=0.01)
        self.critic = mlp(N_FEATURES, hidden, 1, out_gain=1.0)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Categorical:
        return torch.distributions.Categorical(logits=self.policy(obs))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)


@dataclass
class SchedulerModel:
    """A trained scheduler: its networks and what it was trained for."""

    net: SchedulerNet
    task: str
    beta: float
    scaling: FeatureScaling = field(default_factory=FeatureScaling)
    cost_weight: float = 0.0
    return_var: float = 1.0
    """Variance of the discounted returns seen in training: the critic predicts
    returns divided by its square root."""
    history: list[dict[str, Any]] = field(default_factory=list)

    @property
    def max_actors(self) -> int:
        return self.net.max_actors

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "task": self.task,
            "max_actors": self.max_actors, "beta": self.beta, "cost_weight": self.cost_weight,
            "scaling": self.scaling.to_dict(), "hidden": list(HIDDEN),
            "return_var": self.return_var, "history": self.history,
            "policy": self.net.policy.state_dict(), "critic": self.net.critic.state_dict(),
        }


def save_model(model: SchedulerModel, path: Path) -> None:
    """Write the model atomically (a reader never sees half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(model.to_dict(), tmp)
    os.replace(tmp, path)


def load_model(path: Path | str, max_actors: int | None = None,
               field_name: str = "scheduler.minions.model") -> SchedulerModel:
    """Load a model file; refuse one of another format, version or I_max.

    Errors are ConfigError naming `field_name`, what is wrong and the fix.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(field_name, f"file {path} does not exist",
                          "train one with `minions scheduler train` or give the path of a "
                          "model file (best.pt)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a file that is not its own
        raise ConfigError(field_name, f"{path} is not a scheduler model file ({exc})",
                          "give a best.pt or last.pt written by `minions scheduler train`"
                          ) from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ConfigError(field_name, f"{path} is not a scheduler model file",
                          "give a best.pt or last.pt written by `minions scheduler train`")
    if data.get("version") != VERSION:
        raise ConfigError(field_name, f"{path} has model format version "
                          f"{data.get('version')!r}; this minions reads version {VERSION}",
                          "retrain it with this version's `minions scheduler train`")
    if max_actors is not None and data["max_actors"] != max_actors:
        raise ConfigError(field_name, f"{path} was trained for I_max = {data['max_actors']}, "
                          f"the run has max_actors = {max_actors}",
                          f"run with --max-actors {data['max_actors']}, or train a model "
                          f"for {max_actors} (`minions scheduler train --max-actors "
                          f"{max_actors}`)")
    hidden = tuple(int(h) for h in data["hidden"])
    net = SchedulerNet(int(data["max_actors"]), hidden)
    net.policy.load_state_dict(data["policy"])
    net.critic.load_state_dict(data["critic"])
    return SchedulerModel(
        net=net, task=str(data["task"]), beta=float(data["beta"]),
        scaling=FeatureScaling.from_dict(data["scaling"]),
        cost_weight=float(data.get("cost_weight", 0.0)),
        return_var=float(data.get("return_var", 1.0)), history=list(data.get("history", [])))
