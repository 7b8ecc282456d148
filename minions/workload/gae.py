"""Generalised advantage estimation (Schulman et al. 2016), the one copy.

Both learners use it: the workload's PPO (minions.workload.ppo) over a
round's (steps, envs) rollout, and the learned scheduler's PPO
(minions.scheduling.ppo) over whole episodes, one env column each.
"""

from __future__ import annotations

import numpy as np


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over arrays shaped (steps, envs).

    `dones[t]` marks that the episode ended with the transition at t, so
    nothing is bootstrapped across it; `last_values` is V of the observation
    after the last step. Returns (advantages, returns = advantages + values).
    """
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float32)
    last_gae = np.zeros_like(last_values, dtype=np.float32)
    for t in reversed(range(steps)):
        next_values = last_values if t == steps - 1 else values[t + 1]
        not_done = 1.0 - dones[t].astype(np.float32)
        delta = rewards[t] + gamma * next_values * not_done - values[t]
        last_gae = delta + gamma * lam * not_done * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values
