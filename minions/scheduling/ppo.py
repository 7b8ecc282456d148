"""PPO for the scheduler: episodes in, one clipped-surrogate update out.

An episode is one whole training run of the workload; a step is a round.
The critic predicts returns divided by the running std of the discounted
return (the paper's rewards mix seconds and reward units, so their scale
differs by task); advantages are GAE over that scaled reward, normalised
per update.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from minions.scheduling.model import SchedulerModel
from minions.workload.gae import gae
from minions.workload.normalize import RunningMeanStd


@dataclass(frozen=True)
class PPOSettings:
    """The scheduler's PPO hyperparameters (paper Table 1, scheduler column)."""

    learning_rate: float = 0.005
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    epochs: int = 10
    minibatch_size: int = 32
    max_grad_norm: float = 0.5


@dataclass
class Episode:
    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    logps: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)

    def record(self, obs: np.ndarray, action: int, logp: float) -> None:
        self.obs.append(obs)
        self.actions.append(action)
        self.logps.append(logp)

    @property
    def total_reward(self) -> float:
        return float(sum(self.rewards))


class SchedulerPPO:
    """Holds a SchedulerModel, acts with it and updates it."""

    def __init__(self, model: SchedulerModel, settings: PPOSettings | None = None,
                 seed: int = 0) -> None:
        self.model = model
        self.settings = settings or PPOSettings()
        self.optimizer = torch.optim.Adam(model.net.parameters(), lr=self.settings.learning_rate)
        self.ret_rms = RunningMeanStd(())
        self.ret_rms.var = np.array(model.return_var, np.float64)
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, obs: np.ndarray, greedy: bool = False) -> tuple[int, float]:
        """(action index, its log-probability) for one observation."""
        with torch.no_grad():
            dist = self.model.net.distribution(torch.from_numpy(obs))
            if greedy:
                action = int(torch.argmax(dist.logits))
            else:
                action = int(torch.multinomial(dist.probs, 1, generator=self.generator))
            return action, float(dist.log_prob(torch.tensor(action)))

    def update(self, episodes: list[Episode]) -> dict[str, float]:
        s = self.settings
        episodes = [e for e in episodes if e.actions]
        if not episodes:
            return {}
        for e in episodes:   # scale returns before the critic sees them
            g, disc = 0.0, []
            for r in reversed(e.rewards):
                g = r + s.gamma * g
                disc.append(g)
            self.ret_rms.update(np.array(disc))
        scale = float(np.sqrt(self.ret_rms.var) + 1e-8)
        obs = torch.from_numpy(np.stack([o for e in episodes for o in e.obs]))
        actions = torch.tensor([a for e in episodes for a in e.actions])
        old_logp = torch.tensor([p for e in episodes for p in e.logps], dtype=torch.float32)
        with torch.no_grad():
            values = self.model.net.value(obs).numpy()
        adv_parts, ret_parts, start = [], [], 0
        for e in episodes:
            v = values[start:start + len(e.actions)]
            rewards = np.asarray(e.rewards, np.float64)[:, None] / scale   # one env column
            ended = np.zeros(rewards.shape, np.bool_)
            ended[-1] = True   # an episode is a whole run: nothing to bootstrap after it
            a, ret = gae(rewards, v[:, None], ended, np.zeros(1, np.float32),
                         s.gamma, s.gae_lambda)
            adv_parts.append(a[:, 0])
            ret_parts.append(ret[:, 0])
            start += len(e.actions)
        advantages = torch.tensor(np.concatenate(adv_parts), dtype=torch.float32)
        returns = torch.tensor(np.concatenate(ret_parts), dtype=torch.float32)
        n = len(actions)
        stats: dict[str, float] = {}
        for _ in range(s.epochs):
            order = torch.randperm(n, generator=self.generator)
            for lo in range(0, n, s.minibatch_size):
                mb = order[lo:lo + s.minibatch_size]
                mb_adv = advantages[mb]
                if len(mb) > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                dist = self.model.net.distribution(obs[mb])
                logp = dist.log_prob(actions[mb])
                ratio = torch.exp(logp - old_logp[mb])
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * ratio.clamp(1 - s.clip_coef, 1 + s.clip_coef)).mean()
                v_loss = 0.5 * (self.model.net.value(obs[mb]) - returns[mb]).pow(2).mean()
                entropy = dist.entropy().mean()
                loss = pg_loss + s.vf_coef * v_loss - s.ent_coef * entropy
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.model.net.parameters(), s.max_grad_norm)
                self.optimizer.step()
                stats = {"pg_loss": pg_loss.item(), "v_loss": v_loss.item(),
                         "entropy": entropy.item(),
                         "approx_kl": (old_logp[mb] - logp).mean().item()}
        self.model.return_var = float(self.ret_rms.var)
        return stats
