"""What the actor and learner functions compute, free of gRPC.

A warm instance keeps what is safe to reuse between calls: the environments
(reset and reseeded on every call, then restored to the states the call
carries, so a call's result depends only on its request), the policy
module, and the last weights or learner state under their content hash, so
the driver can skip re-sending them.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from minions.config import WorkloadConfig
from minions.errors import WireError
from minions.protocol import (
    Arrays,
    LearnResult,
    LearnStats,
    LearnTask,
    SampleResult,
    SampleStats,
    SampleTask,
)
from minions.runtime.faults import FaultPlan
from minions.serde import first_non_finite, state_hash
from minions.wire import MAX_CALL_STEPS, MAX_ENVS
from minions.workload.envs import (
    SpaceInfo,
    check_env_allowed,
    describe,
    limit_env_imports,
    make_vector_env,
    space_info,
)
from minions.workload.flat_adam import AdamState, FlatAdam
from minions.workload.policy import ActorCritic, check_policy_size
from minions.workload.ppo import make_optimizer, ppo_update
from minions.workload.rollout import ROLLOUT_KEYS, sample
from minions.workload.state import (
    load_optimizer,
    load_weights,
    optimizer_to_arrays,
    weights_to_arrays,
)

POLICY_CACHE = 4
"""Policy modules a warm instance keeps (a run uses one)."""
ENV_CACHE = 2
"""Vector envs an actor keeps, the least recently used closed first (a run uses one)."""
SPACE_CACHE = 8
"""Env descriptions a learner keeps (a run uses one)."""

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class CacheMiss(Exception):
    """The request names cached state this instance does not hold."""


class _HashCache:
    def __init__(self, size: int = 2) -> None:
        self.size = size
        self._items: OrderedDict[str, Any] = OrderedDict()

    def get(self, key: str) -> Any:
        if key not in self._items:
            raise CacheMiss(f"state {key[:12]} is not cached here; send it in full")
        self._items.move_to_end(key)
        return self._items[key]

    def put(self, key: str, value: Any) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)


class _LRU(Generic[K, V]):
    """At most `size` values by key; the least recently used is dropped (and passed
    to `drop`, to close it) before a new one is made."""

    def __init__(self, size: int, drop: Callable[[V], object] | None = None) -> None:
        self.size = size
        self._drop = drop
        self._items: OrderedDict[K, V] = OrderedDict()

    def get(self, key: K, make: Callable[[], V]) -> V:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        while len(self._items) >= self.size:
            _, old = self._items.popitem(last=False)
            if self._drop is not None:
                self._drop(old)
        value = self._items[key] = make()
        return value

    def values(self) -> list[V]:
        return list(self._items.values())

    def __len__(self) -> int:
        return len(self._items)


class _Policies:
    """One policy module per (env id, architecture, normalisation), a few at most."""

    def __init__(self) -> None:
        self._by_key: _LRU[tuple[str, tuple[int, ...], bool, bool], ActorCritic] = \
            _LRU(POLICY_CACHE)

    def get(self, cfg: WorkloadConfig, space: SpaceInfo) -> ActorCritic:
        check_policy_size(space, cfg.hidden_sizes, cfg.shared_trunk)  # before anything is built
        key = (cfg.env_id, cfg.hidden_sizes, cfg.normalize_obs, cfg.shared_trunk)
        return self._by_key.get(key, lambda: ActorCritic.for_workload(space, cfg))


def check_statistics(weights: Arrays) -> None:
    """Refuse observation or return variances below 0 (their square roots scale the
    inputs and rewards)."""
    for name in ("obs_var", "ret_var"):
        if name in weights and (weights[name] < 0).any():
            raise WireError(f"weights {name!r} must be >= 0")


class ActorFunction:
    def __init__(self, env_modules: Sequence[str] = (), env_path: Sequence[str] = (),
                 max_envs: int = MAX_ENVS, max_call_steps: int = MAX_CALL_STEPS) -> None:
        """`env_modules`: the only env modules calls may name, imported from the
        installed packages or `env_path` (limit_env_imports, for the whole process).
        `max_envs`, `max_call_steps`: the most a call may ask for (the runtime's
        settings; the defaults are the wire's, which the driver knows too)."""
        self._env_modules = limit_env_imports(env_modules, env_path)
        self.max_envs, self.max_call_steps = max_envs, max_call_steps
        self._envs: _LRU[tuple[str, int], tuple[gym.vector.VectorEnv, SpaceInfo]] = _LRU(
            ENV_CACHE, lambda entry: entry[0].close())
        self._weights = _HashCache()
        self._policies = _Policies()

    def check_size(self, num_envs: int, steps_per_env: int) -> None:
        """Refuse a Sample too big to answer before building anything for it."""
        if not 0 < num_envs <= self.max_envs:
            raise WireError(f"num_envs {num_envs} is outside 1..{self.max_envs} "
                            "(MINIONS_MAX_ENVS)")
        if not 0 < num_envs * steps_per_env <= self.max_call_steps:
            raise WireError(f"{num_envs} x {steps_per_env} env steps is outside "
                            f"1..{self.max_call_steps} (MINIONS_MAX_CALL_STEPS)")

    def sample(self, task: SampleTask) -> SampleResult:
        setup_start = time.perf_counter()
        self.check_size(task.num_envs, task.steps_per_env)
        cfg = task.workload
        envs, space = self._vector_env(cfg.env_id, task.num_envs)
        policy = self._policies.get(cfg, space)
        weights = task.weights if task.weights is not None else self._weights.get(task.weights_hash)
        check_statistics(weights)
        load_weights(policy, weights)  # checks names, shapes, dtypes, finite values first
        if task.weights is not None:
            self._weights.put(task.weights_hash, weights)
        if task.env_state is not None and not cfg.continue_episodes:
            raise WireError("env_state was sent, but the workload's continue_episodes is off")
        setup = time.perf_counter() - setup_start
        rollout = sample(policy, envs, task.steps_per_env, cfg.gamma, task.seed,
                         space.action_low, space.action_high, start=task.env_state,
                         carry=cfg.continue_episodes,
                         terminal_on_life_loss=cfg.terminal_on_life_loss)
        stats = SampleStats(
            sample_seconds=rollout.sample_seconds, setup_seconds=setup,
            env_steps=rollout.env_steps, episode_returns=rollout.episode_returns,
            episode_lengths=rollout.episode_lengths,
        )
        return SampleResult(rollout.arrays, stats, rollout.env_state)

    def _vector_env(self, env_id: str, n: int) -> tuple[gym.vector.VectorEnv, SpaceInfo]:
        def make() -> tuple[gym.vector.VectorEnv, SpaceInfo]:
            check_env_allowed(env_id, self._env_modules)
            envs = make_vector_env(env_id, n)
            return envs, space_info(envs.envs[0], env_id)

        return self._envs.get((env_id, n), make)

    def close(self) -> None:
        for envs, _ in self._envs.values():
            envs.close()


BATCH_FLOATS = ("logp", "values", "rewards", "bootstrap", "last_values")


def check_batch(batch: Arrays) -> None:
    """Refuse a batch whose arrays are missing, disagree in shape, are of the wrong
    kind or hold NaN or inf."""
    missing = [k for k in ROLLOUT_KEYS if k not in batch]
    if missing:
        raise WireError(f"Learn batch lacks arrays {missing}")
    steps_envs = batch["rewards"].shape
    if len(steps_envs) != 2 or 0 in steps_envs:
        raise WireError(f"batch/rewards must be shaped (steps, envs), got {steps_envs}")
    for key in ("obs", "actions", "logp", "values", "bootstrap", "dones"):
        if batch[key].shape[:2] != steps_envs:
            raise WireError(f"batch/{key} is shaped {batch[key].shape}, expected {steps_envs}+...")
    if batch["last_values"].shape != steps_envs[1:]:
        raise WireError(f"batch/last_values must be shaped ({steps_envs[1]},)")
    for key in BATCH_FLOATS:
        if not np.issubdtype(batch[key].dtype, np.floating):
            raise WireError(f"batch/{key} must be floating point, got {batch[key].dtype}")
    if not (np.issubdtype(batch["obs"].dtype, np.floating) or batch["obs"].dtype == np.uint8):
        raise WireError(f"batch/obs must be floating point or uint8 frames, "
                        f"got {batch['obs'].dtype}")
    if batch["dones"].dtype != np.bool_:
        raise WireError(f"batch/dones must be bool, got {batch['dones'].dtype}")
    for key in ("obs", *BATCH_FLOATS):
        if np.issubdtype(batch[key].dtype, np.floating) and not np.isfinite(batch[key]).all():
            raise WireError(f"batch/{key} holds NaN or inf")


def check_actions(actions: np.ndarray, space: SpaceInfo) -> None:
    """Refuse actions this env could not have taken: Discrete ones integers in 0..n-1
    shaped (steps, envs), Box ones finite floats shaped (steps, envs, action_dim)."""
    if space.discrete:
        n = space.action_dim
        if actions.ndim != 2 or not np.issubdtype(actions.dtype, np.integer):
            raise WireError(f"batch/actions must be integers shaped (steps, envs) for this "
                            f"env's {n} discrete actions")
        if actions.size and (actions.min() < 0 or actions.max() >= n):
            raise WireError(f"batch/actions must be in 0..{n - 1} (this env has {n} actions)")
        return
    if actions.ndim != 3 or actions.shape[2] != space.action_dim \
            or not np.issubdtype(actions.dtype, np.floating):
        raise WireError(f"batch/actions must be floating point shaped (steps, envs, "
                        f"{space.action_dim}) for this env's Box actions")
    if not np.isfinite(actions).all():
        raise WireError("batch/actions holds NaN or inf")


class LearnerFunction:
    def __init__(self, env_modules: Sequence[str] = (), env_path: Sequence[str] = (),
                 faults: FaultPlan | None = None) -> None:
        """As ActorFunction's. `faults`: the injected faults it suffers (the runtime's
        plan; none by default)."""
        self._env_modules = limit_env_imports(env_modules, env_path)
        self._states = _HashCache()
        self._spaces: _LRU[str, SpaceInfo] = _LRU(SPACE_CACHE)
        self._policies = _Policies()
        self._faults = faults if faults is not None else FaultPlan()

    def learn(self, task: LearnTask, receive_seconds: float = 0.0,
              between_epochs: Callable[[], None] | None = None) -> LearnResult:
        """One PPO update; `between_epochs` is called after each epoch but the last (the
        runtime re-fits its torch threads there)."""
        if not (math.isfinite(task.kl_coef) and task.kl_coef >= 0):
            raise WireError("kl_coef must be a finite number >= 0")
        check_batch(task.batch)
        cfg = task.workload
        space = self._space(cfg.env_id)
        check_actions(task.batch["actions"], space)
        obs_shape = task.batch["obs"].shape[2:]
        if obs_shape != space.obs_shape:
            raise WireError(f"batch/obs has observations {obs_shape}, env has {space.obs_shape}")
        if (task.batch["obs"].dtype == np.uint8) != space.image:
            raise WireError(f"batch/obs is {task.batch['obs'].dtype}; this env's observations "
                            f"are {'uint8 frames' if space.image else 'floating point'}")
        model = self._policies.get(cfg, space)
        if task.weights is None:
            weights, opt_state = self._states.get(task.state_hash)
        else:
            weights, opt_state = task.weights, task.optimizer or {}
        check_statistics(weights)
        load_weights(model, weights)  # checks names, shapes, dtypes, finite values first
        optimizer = make_optimizer(model, cfg)
        load_optimizer(model, optimizer, opt_state)  # likewise
        update = ppo_update(model, optimizer, task.batch, cfg, task.kl_coef, task.seed,
                            between_epochs)
        new_weights = weights_to_arrays(model)
        new_opt = optimizer_to_arrays(model, optimizer)
        if first_non_finite(new_weights) or first_non_finite(new_opt):
            raise WireError("the update produced NaN or inf weights (the batch or the state "
                            "made it diverge); nothing was kept")
        new_hash = state_hash(new_weights, new_opt)
        self._states.put(new_hash, (new_weights, new_opt))
        stats = LearnStats(
            loss=update.loss, policy_loss=update.policy_loss, value_loss=update.value_loss,
            entropy=update.entropy, approx_kl=update.approx_kl, kl=update.kl,
            clip_fraction=update.clip_fraction, explained_variance=update.explained_variance,
            kl_coef=update.kl_coef, receive_seconds=receive_seconds,
            learn_seconds=update.learn_seconds, samples=update.samples,
        )
        if self._faults.poisons_learn():  # injected: a reply whose weights went bad
            new_weights = {k: np.full_like(v, np.nan) if np.issubdtype(v.dtype, np.floating)
                           else v for k, v in new_weights.items()}
        return LearnResult(new_hash, new_weights, new_opt, stats)

    def _space(self, env_id: str) -> SpaceInfo:
        def make() -> SpaceInfo:
            check_env_allowed(env_id, self._env_modules)
            return describe(env_id)

        return self._spaces.get(env_id, make)


def warm_up(role: str) -> None:
    """Pay one-time lazy initialisation during the cold start, not in the first call.

    A learner takes one backward pass and one flat Adam step on a one-value model
    (autograd's engine and the fused kernel start on their first use, a few ms).
    It never builds a `torch.optim.Adam`, whose first construction imports
    torch._dynamo (1.4-1.6 s here; minions.workload.flat_adam says why none is needed).
    """
    if role in ("learner", "any"):
        model = nn.Linear(1, 1, bias=False)
        with FlatAdam(model, AdamState(model.parameters(), lr=0.0)) as flat:
            model(torch.zeros(1, 1)).sum().backward()
            flat.clip_grad_norm_(1.0)
            flat.step()


def set_threads(threads: int) -> None:
    torch.set_num_threads(threads)
    with contextlib.suppress(RuntimeError):  # settable once, before any parallel work
        torch.set_num_interop_threads(1)
