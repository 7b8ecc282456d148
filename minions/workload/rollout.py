"""Actor side: step a vector of environments with batched policy inference.

A rollout depends only on its arguments: the envs are reset with its seed
and, when `start` carries the envs' states from the previous round
(minions.workload.carry), restored to them, then stepped `steps` times each.
Rewards stay raw; a time-limit truncation adds `gamma * V(final_obs)`
in `bootstrap` (in the value's units), which the learner adds to the
(scaled) reward so it can treat every episode end alike.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from minions.workload import carry as carry_state
from minions.workload.policy import LOG_2PI, ActorCritic, in_batches

ROLLOUT_KEYS = ("obs", "actions", "logp", "values", "rewards", "bootstrap", "dones",
                "last_values")


@dataclass
class Rollout:
    """Arrays shaped (steps, envs, ...), plus the episodes that finished."""

    arrays: dict[str, np.ndarray]
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    sample_seconds: float = 0.0
    env_state: dict[str, np.ndarray] = field(default_factory=dict)
    """The envs' states at the end (`carry=True` and envs that can be carried), else empty."""

    @property
    def env_steps(self) -> int:
        return int(self.arrays["rewards"].size)


@torch.inference_mode()
def sample(
    policy: ActorCritic,
    envs: object,
    steps: int,
    gamma: float,
    seed: int,
    action_low: np.ndarray | None = None,
    action_high: np.ndarray | None = None,
    start: dict[str, np.ndarray] | None = None,
    carry: bool = False,
    terminal_on_life_loss: bool = False,
) -> Rollout:
    """Collect `steps` transitions from every env of `envs` (a gymnasium vector env).

    Each step costs one batched forward pass of the policy network (in numpy
    for an MLP: `ActorCritic.numpy_dist_params`) and nothing else in torch:
    the noise is drawn for the whole rollout up front
    (Gaussian noise for Box actions, Gumbel noise for Discrete ones:
    argmax(logits + Gumbel) samples the softmax), log-probabilities follow
    from it in one vectorised pass afterwards, and the critic's values come
    from one batched forward over all the rollout's observations. Only a
    truncation (rare) runs the critic inside the loop, for its bootstrap.
    Runs in inference mode; only numpy arrays leave it.

    `start`: the envs' states to go on from (`carry.snapshot`), episodes' running
    returns and lengths included, so a finished episode reports its whole return.
    `carry`: return the envs' states at the end, for the next round's `start`.
    `terminal_on_life_loss`: a step whose info says `life_lost` is marked done for
    the learner (no bootstrap past it); the episode's return and length go on.
    """
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)  # type: ignore[attr-defined]
    n = obs.shape[0]
    running_return = np.zeros(n, dtype=np.float64)
    running_length = np.zeros(n, dtype=np.int64)
    if start is not None:
        obs, running_return, running_length = carry_state.restore(envs, obs, start)  # type: ignore[arg-type]
    discrete = policy.discrete
    # frames stay uint8 (a quarter of the bytes, and the CNN scales them itself)
    obs_buf = np.zeros((steps, *obs.shape), dtype=np.uint8 if policy.image else np.float32)
    if discrete:
        params_buf = np.zeros((steps, n, policy.action_dim), np.float32)
        noise = np.asarray(rng.gumbel(size=params_buf.shape), np.float32)
        act_buf = np.zeros((steps, n), np.int64)
    else:
        noise = rng.standard_normal((steps, n, policy.action_dim), dtype=np.float32)
        std = policy.log_std.exp().numpy()
        act_buf = np.zeros((steps, n, policy.action_dim), np.float32)
    rew_buf = np.zeros((steps, n), dtype=np.float32)
    boot_buf = np.zeros((steps, n), dtype=np.float32)
    done_buf = np.zeros((steps, n), dtype=np.bool_)
    returns: list[float] = []
    lengths: list[int] = []

    numpy_params = policy.numpy_dist_params()
    for t in range(steps):
        obs_buf[t] = obs
        params = (numpy_params(obs_buf[t]) if numpy_params is not None
                  else policy.dist_params(torch.from_numpy(obs_buf[t])).numpy())
        if discrete:
            params_buf[t] = params
            act_buf[t] = np.argmax(params + noise[t], axis=-1)
            env_action = act_buf[t]
        else:
            np.multiply(noise[t], std, out=act_buf[t])
            act_buf[t] += params
            env_action = np.clip(act_buf[t], action_low, action_high)
        obs, reward, terminated, truncated, info = envs.step(env_action)  # type: ignore[attr-defined]
        rew_buf[t] = reward
        done = terminated | truncated
        done_buf[t] = done
        if terminal_on_life_loss and "life_lost" in info:
            done_buf[t] |= info["life_lost"] & info["_life_lost"]
        running_return += reward
        running_length += 1
        if done.any():
            cut = truncated & ~terminated
            if cut.any():
                final = np.stack([info["final_obs"][i] for i in np.flatnonzero(cut)])
                bootstrap = policy.value(torch.from_numpy(final.astype(obs_buf.dtype)))
                boot_buf[t, cut] = gamma * bootstrap.numpy()
            for i in np.flatnonzero(done):
                returns.append(float(running_return[i]))
                lengths.append(int(running_length[i]))
            running_return[done] = 0.0
            running_length[done] = 0

    if discrete:
        logp = log_softmax(params_buf)
        logp_buf = np.take_along_axis(logp, act_buf[..., None], -1)[..., 0]
    else:
        # log N(a; mu, std) with a = mu + std * noise
        const = float(policy.log_std.sum()) + 0.5 * policy.action_dim * LOG_2PI
        logp_buf = -0.5 * np.square(noise).sum(-1) - const
    last_values = policy.value(torch.from_numpy(np.asarray(obs, dtype=obs_buf.dtype))).numpy()
    arrays = {
        "obs": obs_buf, "actions": act_buf, "logp": logp_buf.astype(np.float32),
        "values": _values(policy, obs_buf), "rewards": rew_buf, "bootstrap": boot_buf,
        "dones": done_buf, "last_values": last_values.astype(np.float32),
    }
    env_state = (carry_state.snapshot(envs, obs, running_return, running_length)  # type: ignore[arg-type]
                 if carry else {})
    return Rollout(arrays, returns, lengths, time.perf_counter() - started, env_state)


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """log softmax over the last axis, shifted by the max so exp cannot overflow."""
    shifted = logits - logits.max(-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def _values(policy: ActorCritic, obs: np.ndarray) -> np.ndarray:
    """V of every observation of the rollout, in batches, shaped (steps, envs)."""
    flat = torch.from_numpy(obs.reshape(-1, *obs.shape[2:]))
    values = in_batches(policy.value, flat, policy.image).numpy()
    return values.astype(np.float32).reshape(obs.shape[:2])


def concat_rollouts(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Join rollouts of equal length along the env axis (axis 1; axis 0 for last_values)."""
    return {
        key: np.concatenate([p[key] for p in parts], axis=0 if key == "last_values" else 1)
        for key in ROLLOUT_KEYS
    }
