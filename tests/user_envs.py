"""Tiny user environments for tests/test_workloads.py, loaded by `module:attr`.

Importable as `tests.user_envs` from the repository root (pytest's rootdir);
function runtimes, which never import from their working directory, load it
from the folder the driver found it in (MINIONS_ENV_PATH).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

EPISODE_STEPS = 8


class MatchSign(gym.Env[np.ndarray, np.int64]):
    """Observe +-1, earn 1 for the action that matches its sign (1 for +, 0 for -).

    Random play earns half of EPISODE_STEPS per episode, a learned policy all of it.
    """

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self) -> None:
        self._sign = 1.0
        self._t = 0

    def _observe(self) -> np.ndarray:
        self._sign = 1.0 if self.np_random.random() < 0.5 else -1.0
        return np.array([self._sign], np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._t = 0
        return self._observe(), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        reward = 1.0 if (int(action) == 1) == (self._sign > 0) else 0.0
        self._t += 1
        return self._observe(), reward, self._t >= EPISODE_STEPS, False, {}


def make_match_sign() -> gym.Env:
    """A factory: refused as `module:function`, made when declared as an entry point."""
    return MatchSign()


class DictObservations(MatchSign):
    observation_space = gym.spaces.Dict(  # type: ignore[assignment]
        {"sign": gym.spaces.Box(-1.0, 1.0, (1,), np.float32)})


class MultiBinaryActions(MatchSign):
    action_space = gym.spaces.MultiBinary(3)  # type: ignore[assignment]


NOT_AN_ENV = 42

gym.register(id="MinionsUser/MatchSign-v0", entry_point=MatchSign, max_episode_steps=100)
