"""Learner side: the PPO update, in the paper's (and CleanRL's) words."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from minions.config import WorkloadConfig
from minions.workload.gae import gae
from minions.workload.policy import ActorCritic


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


def make_optimizer(model: nn.Module, cfg: WorkloadConfig) -> torch.optim.Adam:
    # fused: one kernel for the whole Adam step instead of a Python loop over
    # the parameters (the same update rule; ~2.5x faster on CPU, ~6% of an update)
    return torch.optim.Adam(model.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)


def ppo_update(
    model: ActorCritic,
    optimizer: torch.optim.Optimizer,
    rollout: dict[str, np.ndarray],
    cfg: WorkloadConfig,
    kl_coef: float,
    seed: int,
) -> UpdateStats:
    """One PPO update (epochs x minibatches) on a round's rollout, in place."""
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
        b_old_params = model.dist_params(b_obs)
    old_log_std = None if model.discrete else model.log_std.detach().clone()

    generator = torch.Generator().manual_seed(seed)
    minibatch = min(cfg.minibatch_size, batch_size)
    clip_fracs: list[float] = []
    for _epoch in range(cfg.epochs):
        order = torch.randperm(batch_size, generator=generator)
        for lo in range(0, batch_size - minibatch + 1, minibatch):
            mb = order[lo : lo + minibatch]
            new_logp, entropy, new_values, params = model.evaluate(b_obs[mb], b_actions[mb])
            log_ratio = new_logp - b_logp[mb]
            ratio = log_ratio.exp()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - log_ratio).mean()
                clip_fracs.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean().item())

            mb_advantages = b_advantages[mb]
            if cfg.normalize_advantages and minibatch > 1:
                mb_std = mb_advantages.std()
                mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_std + 1e-8)

            # clipped surrogate objective
            pg_loss1 = -mb_advantages * ratio
            pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
            pg_loss = torch.max(pg_loss1, pg_loss2).mean()
            v_loss = 0.5 * (new_values - b_returns[mb]).square().mean()
            entropy_loss = entropy.mean()
            loss = pg_loss - cfg.ent_coef * entropy_loss + cfg.vf_coef * v_loss
            if kl_coef > 0:
                # KL(pi_old || pi_new), the penalty RLlib adds
                kl_penalty = model.kl(b_old_params[mb], params, p_log_std=old_log_std).mean()
                loss = loss + kl_coef * kl_penalty

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()

    with torch.no_grad():
        new_params = model.dist_params(b_obs)
        # the paper's D_KL: sum_a pi_k log(pi_k / pi_{k-1}), averaged over the batch
        kl = model.kl(new_params, b_old_params, q_log_std=old_log_std).mean().item()
        values_now = b_values.numpy()
        var_returns = float(np.var(returns_np))
        residual = float(np.var(returns_np.reshape(-1) - values_now))
        explained = float("nan") if var_returns == 0 else 1.0 - residual / var_returns
    return UpdateStats(
        loss=float(loss.item()), policy_loss=float(pg_loss.item()), value_loss=float(v_loss.item()),
        entropy=float(entropy_loss.item()), approx_kl=float(approx_kl.item()), kl=kl,
        clip_fraction=float(np.mean(clip_fracs)) if clip_fracs else 0.0,
        explained_variance=explained, kl_coef=adapt_kl_coef(kl_coef, kl, cfg.kl_target),
        learn_seconds=time.perf_counter() - start, samples=batch_size,
    )

