"""Learner side: the PPO update, in the paper's (and CleanRL's) words."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from minions.config import WorkloadConfig
from minions.workload.flat_adam import AdamLike, AdamState, FlatAdam
from minions.workload.gae import gae
from minions.workload.mlp_update import MlpMinibatches
from minions.workload.policy import ActorCritic, in_batches


def adapt_kl_coef(kl_coef: float, kl: float, kl_target: float) -> float:
    """RLlib's adaptive KL rule, which the paper's Table 1 uses."""
    if kl > 2.0 * kl_target:
        return kl_coef * 1.5
    if kl < 0.5 * kl_target:
        return kl_coef * 0.5
    return kl_coef


@dataclass
class UpdateStats:
    loss: float
    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    kl: float
    clip_fraction: float
    explained_variance: float
    kl_coef: float
    learn_seconds: float
    samples: int


def make_optimizer(model: nn.Module, cfg: WorkloadConfig) -> AdamState:
    """The state's holder: ppo_update steps it through FlatAdam (one fused kernel over
    one buffer)."""
    return AdamState(model.parameters(), lr=cfg.learning_rate, eps=1e-5)


class TorchMinibatches:
    """ppo_update's minibatch steps through torch autograd: any policy, the CNN included.

    Built inside the update's FlatAdam; `epoch` gives each epoch's shuffled
    samples, `step` takes one minibatch step, `last` reports the last step.
    minions.workload.mlp_update.MlpMinibatches takes the same steps in numpy.
    """

    def __init__(self, model: ActorCritic, flat: FlatAdam, obs: torch.Tensor,
                 cfg: WorkloadConfig, kl_coef: float, old_log_std: torch.Tensor | None) -> None:
        self._model, self._flat, self._obs, self._cfg = model, flat, obs, cfg
        self._kl_coef, self._old_log_std = kl_coef, old_log_std
        self._clipped = torch.zeros((), dtype=torch.int64)
        self._summary: tuple[float, ...] = ()

    @property
    def clipped(self) -> int:
        """Samples whose ratio was outside the clip range, over every step so far."""
        return int(self._clipped)

    def epoch(self, order: torch.Tensor, actions: torch.Tensor, logp: torch.Tensor,
              advantages: torch.Tensor, returns: torch.Tensor,
              old_params: torch.Tensor | None) -> None:
        self._order, self._actions, self._logp = order, actions, logp
        self._advantages, self._returns, self._old_params = advantages, returns, old_params

    def step(self, mb: slice, report: bool = False) -> None:
        """One gradient step on the epoch's samples `mb`; `report` keeps its loss terms."""
        cfg, model = self._cfg, self._model
        new_logp, entropy, new_values, params = model.evaluate(self._obs[self._order[mb]],
                                                               self._actions[mb])
        log_ratio = new_logp - self._logp[mb]
        ratio = log_ratio.exp()
        mb_advantages = self._advantages[mb]

        # clipped surrogate objective
        pg_loss1 = -mb_advantages * ratio
        pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
        pg_loss = torch.max(pg_loss1, pg_loss2).mean()
        v_loss = 0.5 * (new_values - self._returns[mb]).square().mean()
        entropy_loss = entropy.mean()
        loss = pg_loss - cfg.ent_coef * entropy_loss + cfg.vf_coef * v_loss
        if self._old_params is not None:
            # KL(pi_old || pi_new), the penalty RLlib adds
            kl_penalty = model.kl(self._old_params[mb], params, p_log_std=self._old_log_std)
            loss = loss + self._kl_coef * kl_penalty.mean()

        self._flat.zero_grad()
        loss.backward()
        with torch.no_grad():
            self._clipped += ((ratio - 1.0).abs() > cfg.clip_coef).sum()
            if report:  # approx KL as CleanRL reports it
                approx_kl = ((ratio - 1) - log_ratio).mean()
                self._summary = tuple(float(t) for t in (loss, pg_loss, v_loss, entropy_loss,
                                                         approx_kl))
        self._flat.clip_grad_norm_(cfg.max_grad_norm)
        self._flat.step()

    def last(self) -> tuple[float, ...]:
        """(loss, policy loss, value loss, entropy, approx KL) of the last step reported."""
        return self._summary


def ppo_update(
    model: ActorCritic,
    optimizer: AdamLike,
    rollout: dict[str, np.ndarray],
    cfg: WorkloadConfig,
    kl_coef: float,
    seed: int,
    between_epochs: Callable[[], None] | None = None,
) -> UpdateStats:
    """One PPO update (epochs x minibatches) on a round's rollout, in place.

    `between_epochs`, if given, is called after every epoch but the last: a place to
    adapt to the machine (the local runtime re-fits its torch threads there) that
    leaves the update's arithmetic alone.
    """
    start = time.perf_counter()
    scale = model.reward_scale() if cfg.scale_rewards else 1.0
    raw = np.sign(rollout["rewards"]) if cfg.clip_rewards else rollout["rewards"]
    rewards = raw / np.float32(scale) + rollout["bootstrap"]
    advantages_np, returns_np = gae(
        rewards, rollout["values"], rollout["dones"], rollout["last_values"],
        cfg.gamma, cfg.gae_lambda,
    )
    obs_shape = rollout["obs"].shape[2:]
    b_obs = torch.from_numpy(np.ascontiguousarray(rollout["obs"]).reshape(-1, *obs_shape))
    actions = rollout["actions"]
    b_actions = torch.from_numpy(actions.reshape(-1, *actions.shape[2:]))
    b_logp = torch.from_numpy(rollout["logp"].reshape(-1))
    b_advantages = torch.from_numpy(advantages_np.reshape(-1))
    b_returns = torch.from_numpy(returns_np.reshape(-1))
    b_values = torch.from_numpy(rollout["values"].reshape(-1))
    batch_size = b_obs.shape[0]

    # the policy before this update: its params on the batch and (Box) its log std
    with torch.no_grad():
        b_old_params = in_batches(model.dist_params, b_obs, model.image)
    old_log_std = None if model.discrete else model.log_std.detach().clone()

    generator = torch.Generator().manual_seed(seed)
    minibatch = min(cfg.minibatch_size, batch_size)
    minibatches = batch_size // minibatch  # a remainder short of a minibatch is left out
    used = minibatches * minibatch
    with FlatAdam(model, optimizer) as flat:
        steps: TorchMinibatches | MlpMinibatches
        if cfg.numpy_update and not model.image:
            steps = MlpMinibatches(model, flat, b_obs, cfg, kl_coef, old_log_std)
        else:
            steps = TorchMinibatches(model, flat, b_obs, cfg, kl_coef, old_log_std)
        for epoch in range(cfg.epochs):
            if epoch and between_epochs is not None:
                between_epochs()
            # one gather per epoch, then each minibatch is a slice: the per-step cost of a
            # small net is its ops' count, not their size (observations, which can be
            # most of the batch's memory, are still gathered a minibatch at a time)
            order = torch.randperm(batch_size, generator=generator)[:used]
            e_advantages = b_advantages[order].view(minibatches, minibatch)
            if cfg.normalize_advantages and minibatch > 1:  # per minibatch, as CleanRL
                e_advantages = ((e_advantages - e_advantages.mean(1, keepdim=True))
                                / (e_advantages.std(1, keepdim=True) + 1e-8))
            steps.epoch(order, b_actions[order], b_logp[order], e_advantages.reshape(-1),
                        b_returns[order], b_old_params[order] if kl_coef > 0 else None)
            for lo in range(0, used, minibatch):
                steps.step(slice(lo, lo + minibatch),
                           report=epoch == cfg.epochs - 1 and lo + minibatch == used)
    loss, pg_loss, v_loss, entropy, approx_kl = steps.last()
    clip_fraction = steps.clipped / (cfg.epochs * used)

    with torch.no_grad():
        new_params = in_batches(model.dist_params, b_obs, model.image)
        # the paper's D_KL: sum_a pi_k log(pi_k / pi_{k-1}), averaged over the batch
        kl = model.kl(new_params, b_old_params, q_log_std=old_log_std).mean().item()
        values_now = b_values.numpy()
        var_returns = float(np.var(returns_np))
        residual = float(np.var(returns_np.reshape(-1) - values_now))
        explained = float("nan") if var_returns == 0 else 1.0 - residual / var_returns
    return UpdateStats(
        loss=loss, policy_loss=pg_loss, value_loss=v_loss, entropy=entropy,
        approx_kl=approx_kl, kl=kl,
        clip_fraction=clip_fraction,
        explained_variance=explained, kl_coef=adapt_kl_coef(kl_coef, kl, cfg.kl_target),
        learn_seconds=time.perf_counter() - start, samples=batch_size,
    )

