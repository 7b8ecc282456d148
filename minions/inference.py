"""A trained policy to act with: `load_policy(run_dir).act(obs)`.

The policy is the run's ActorCritic with the weights of its last checkpoint,
observation statistics included (they are buffers of the model), so
observations are normalised exactly as the actors of the next round would
have: give it raw observations from `make_env(policy.env_id)`.

    from minions.inference import load_policy
    from minions.workload.envs import make_env

    policy = load_policy("runs/cp")
    env = make_env(policy.env_id)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from minions import rundir
from minions.config import WorkloadConfig, load_run_config
from minions.errors import ConfigError, RecoveryError, RunDirectoryError, WireError
from minions.recovery import CHECKPOINT, read_checkpoint
from minions.workload.envs import SpaceInfo, describe
from minions.workload.policy import ActorCritic
from minions.workload.state import load_weights

CONFIG = "config.json"

Seed = int | np.random.Generator | None
"""A sampling seed, a numpy Generator to draw from, or None (the policy's own)."""


class Policy:
    """A run's policy in eval mode: numpy observations in, numpy actions out.

    `act` takes one observation (shaped `space.obs_shape`) or a batch (one more
    leading axis) and answers one action or a batch. Deterministic: the argmax of
    the logits (Discrete, int64) or the Gaussian's mean clipped to the action
    bounds (Box, float32). Stochastic: a sample from the policy (for Box clipped
    to the bounds, which is what the env got during training).
    """

    def __init__(self, workload: WorkloadConfig, space: SpaceInfo, model: ActorCritic) -> None:
        self.workload = workload
        self.space = space
        self.model = model.eval()
        self._rng = np.random.default_rng()

    @classmethod
    def from_weights(cls, workload: WorkloadConfig, space: SpaceInfo,
                     weights: dict[str, np.ndarray]) -> Policy:
        """The policy that `weights` (ActorCritic state, statistics buffers included)
        make for `workload` on `space`; raises WireError when they do not fit."""
        with torch.random.fork_rng(devices=[]):  # the init must not move the caller's RNG
            model = ActorCritic.for_workload(space, workload)
        load_weights(model, weights)
        return cls(workload, space, model)

    @property
    def env_id(self) -> str:
        return self.workload.env_id

    def _batch(self, obs: object) -> tuple[torch.Tensor, bool]:
        """Observations as a (batch, *obs_shape) tensor of the policy's dtype, and
        whether a single observation was given."""
        array = np.asarray(obs)
        shape = self.space.obs_shape
        if array.shape == shape:
            single = True
            array = array[None]
        elif array.ndim == len(shape) + 1 and array.shape[1:] == shape:
            single = False
        else:
            raise ValueError(f"observation shaped {array.shape}: this policy takes one "
                             f"observation shaped {shape} or a batch of them shaped "
                             f"{(-1, *shape)} (N observations)")
        dtype = self.space.obs_dtype
        if self.space.image and array.dtype != np.uint8:
            raise ValueError(f"image observations must be uint8 frames (as the env gives "
                             f"them), got {array.dtype}")
        array = np.ascontiguousarray(array, dtype=dtype)
        if not array.flags.writeable:  # torch.from_numpy warns about read-only arrays
            array = array.copy()
        return torch.from_numpy(array), single

    @torch.inference_mode()
    def params(self, obs: object) -> np.ndarray:
        """The action distribution's parameters for a batch (or one observation):
        logits (Discrete) or means (Box), float32."""
        batch, single = self._batch(obs)
        params = self.model.dist_params(batch).numpy()
        return params[0] if single else params

    @torch.inference_mode()
    def act(self, obs: object, deterministic: bool = True, seed: Seed = None) -> np.ndarray:
        """The action for one observation, or actions for a batch (see the class).

        `seed` (stochastic only): an int seeds a new generator for this call, a numpy
        Generator is drawn from (pass the same one call after call for a seeded
        episode), None draws from the policy's own unseeded generator.
        """
        batch, single = self._batch(obs)
        params = self.model.dist_params(batch).numpy()
        if deterministic:
            actions = self._deterministic(params)
        else:
            rng = seed if isinstance(seed, np.random.Generator) else \
                self._rng if seed is None else np.random.default_rng(seed)
            actions = self._sample(params, rng)
        return actions[0] if single else actions

    def _deterministic(self, params: np.ndarray) -> np.ndarray:
        if self.space.discrete:
            return np.argmax(params, axis=-1).astype(np.int64)
        return self._clip(params)

    def _sample(self, params: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """As the actors sample: argmax(logits + Gumbel noise) samples the softmax; a
        Box action is mean + std * N(0, 1), clipped as the env got it."""
        if self.space.discrete:
            noise = rng.gumbel(size=params.shape).astype(np.float32)
            return np.argmax(params + noise, axis=-1).astype(np.int64)
        std = self.model.log_std.detach().exp().numpy()
        noise = rng.standard_normal(params.shape, dtype=np.float32)
        return self._clip(params + noise * std)

    def _clip(self, actions: np.ndarray) -> np.ndarray:
        low, high = self.space.action_low, self.space.action_high
        if low is not None and high is not None:
            actions = np.clip(actions, low, high)
        return np.asarray(actions, np.float32)

    def __repr__(self) -> str:
        kind = f"Discrete({self.space.action_dim})" if self.space.discrete \
            else f"Box({self.space.action_dim})"
        return f"Policy({self.env_id!r}, obs {self.space.obs_shape}, actions {kind})"


@contextmanager
def one_thread(enabled: bool = True) -> Iterator[None]:
    """torch on one thread while it runs, for an MLP acting on one observation at a
    time: a forward pass that small is not worth splitting, and on a busy machine a
    second thread makes it several times slower (CartPole's MLP: about 0.1 ms on one
    thread, 0.7 ms on two of a loaded 2-core machine). The Atari CNN is big enough to
    gain from threads (0.9 ms on two, 1.2 ms on one): pass enabled=False for images."""
    threads = torch.get_num_threads()
    if enabled:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if enabled:
            torch.set_num_threads(threads)


def _workload(run_dir: Path) -> WorkloadConfig:
    """The workload of the run in `run_dir`, from its config.json."""
    if not run_dir.is_dir():
        raise RunDirectoryError(f"{run_dir} is not a folder; give the folder of a run: "
                                "runs/<run id> (the one with config.json and checkpoint.pt)")
    if not (run_dir / CONFIG).is_file():
        raise RunDirectoryError(f"{run_dir} is not a run folder: it has no {CONFIG}; give "
                                "the folder of a run: runs/<run id>")
    # config.json names the env, whose module would be imported: read only the user's own
    rundir.check_private(run_dir)
    try:
        config, _ = load_run_config(run_dir)
    except ConfigError as exc:
        if exc.field != "--resume":
            raise
        raise RunDirectoryError(f"{exc.problem}; it is not a run folder minions can "
                                "read") from exc
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise RunDirectoryError(f"{run_dir / CONFIG} is not a run's config ({exc!r} is "
                                "missing or malformed)") from exc
    return config.workload


def load_policy(run_dir: str | os.PathLike[str]) -> Policy:
    """The policy of the run in `run_dir`: its config.json's workload with the weights of
    its checkpoint.pt (read with `torch.load(weights_only=True)`).

    Raises RunDirectoryError for a folder that is not a run's, RecoveryError for a
    checkpoint that is missing, unreadable or does not fit the run's policy, and
    WorkloadError when the run's env cannot be made here.
    """
    run_dir = Path(run_dir)
    workload = _workload(run_dir)
    path = run_dir / CHECKPOINT
    data = read_checkpoint(run_dir, workload.to_json(), "loaded")
    if data is None:
        raise RecoveryError(
            f"{path} does not exist: the run has not finished a round yet (a checkpoint is "
            f"written after each round, or every checkpoint_every rounds); train it further "
            f"with `minions deploy --resume {run_dir}`")
    tensors = data.get("weights")
    if not isinstance(tensors, dict) or not all(isinstance(t, torch.Tensor)
                                                for t in tensors.values()):
        raise RecoveryError(f"{path} holds no policy weights; it is damaged")
    weights = {str(name): t.numpy() for name, t in tensors.items()}
    space = describe(workload.env_id)
    try:
        return Policy.from_weights(workload, space, weights)
    except WireError as exc:
        raise RecoveryError(
            f"{path} does not fit the policy that {run_dir / CONFIG} describes for "
            f"{workload.env_id} ({exc}); was the env changed since the run was trained? Use "
            "the env version the run was trained on") from exc
