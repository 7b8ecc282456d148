"""What crosses the wire, as plain dataclasses (minions.serde maps them to protobuf)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from minions.config import WorkloadConfig

Arrays = dict[str, np.ndarray]


@dataclass
class SampleTask:
    workload: WorkloadConfig
    weights_hash: str
    weights: Arrays | None
    """None when the actor already holds `weights_hash`."""
    seed: int
    num_envs: int
    steps_per_env: int
    env_state: Arrays | None = None
    """The envs' states to go on from (minions.workload.carry), or None: new episodes."""


@dataclass
class SampleStats:
    sample_seconds: float = 0.0
    setup_seconds: float = 0.0
    env_steps: int = 0
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)


@dataclass
class SampleResult:
    rollout: Arrays
    stats: SampleStats
    env_state: Arrays = field(default_factory=dict)
    """The envs' states at the end, when the workload continues episodes and the env
    can be carried; empty otherwise."""


@dataclass
class LearnTask:
    workload: WorkloadConfig
    state_hash: str
    weights: Arrays | None
    optimizer: Arrays | None
    """Both None when the learner already holds `state_hash`."""
    batch: Arrays
    kl_coef: float
    seed: int


@dataclass
class LearnStats:
    loss: float = 0.0
    policy_loss: float = 0.0
    value_loss: float = 0.0
    entropy: float = 0.0
    approx_kl: float = 0.0
    kl: float = 0.0
    clip_fraction: float = 0.0
    explained_variance: float = 0.0
    kl_coef: float = 0.0
    receive_seconds: float = 0.0
    learn_seconds: float = 0.0
    samples: int = 0


@dataclass
class LearnResult:
    state_hash: str
    weights: Arrays
    optimizer: Arrays
    stats: LearnStats
