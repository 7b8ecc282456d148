"""GAE as a pure function, against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from minions.workload.gae import gae


def col(*xs: float) -> np.ndarray:
    """A (steps, 1) float32 array: one env."""
    return np.array(xs, dtype=np.float32).reshape(-1, 1)


def flags(*xs: int) -> np.ndarray:
    return np.array(xs, dtype=np.bool_).reshape(-1, 1)


def test_single_episode_ending_by_hand() -> None:
    # gamma = 0.9, lambda = 0.8, so gamma * lambda = 0.72; the episode ends at t = 2
    rewards, values = col(1, 1, 1), col(0.5, 0.4, 0.3)
    dones = flags(0, 0, 1)
    last_values = np.array([100.0], dtype=np.float32)  # after a done: must be ignored
    adv, ret = gae(rewards, values, dones, last_values, gamma=0.9, lam=0.8)
    # t=2: delta = 1 - 0.3 = 0.7
    # t=1: delta = 1 + 0.9 * 0.3 - 0.4 = 0.87; A = 0.87 + 0.72 * 0.7 = 1.374
    # t=0: delta = 1 + 0.9 * 0.4 - 0.5 = 0.86; A = 0.86 + 0.72 * 1.374 = 1.84928
    np.testing.assert_allclose(adv[:, 0], [1.84928, 1.374, 0.7], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [2.34928, 1.774, 1.0], rtol=1e-6)
    assert adv.shape == rewards.shape
    assert adv.dtype == np.float32


def test_bootstraps_from_last_values_when_not_done() -> None:
    rewards, values = col(1, 0), col(0, 0)
    dones = flags(0, 0)
    adv, ret = gae(rewards, values, dones, np.array([2.0], np.float32), gamma=0.5, lam=1.0)
    # t=1: delta = 0 + 0.5 * 2 = 1; t=0: delta = 1 + 0.5 * 0 = 1, A = 1 + 0.5 * 1 = 1.5
    np.testing.assert_allclose(adv[:, 0], [1.5, 1.0])
    np.testing.assert_allclose(ret[:, 0], [1.5, 1.0])
    # the same rollout with a different bootstrap value moves every advantage
    adv0, _ = gae(rewards, values, dones, np.array([0.0], np.float32), gamma=0.5, lam=1.0)
    np.testing.assert_allclose(adv0[:, 0], [1.0, 0.0])


def discounted_returns(rewards, dones, last_values, gamma):  # type: ignore[no-untyped-def]
    """Monte-Carlo returns per env, cut at dones, bootstrapped at the end."""
    steps, envs = rewards.shape
    out = np.zeros((steps, envs), dtype=np.float64)
    for e in range(envs):
        running = float(last_values[e])
        for t in reversed(range(steps)):
            if dones[t, e]:
                running = 0.0
            running = float(rewards[t, e]) + gamma * running
            out[t, e] = running
    return out


@pytest.mark.parametrize("with_dones", [False, True])
def test_lambda_one_is_discounted_return_minus_value(with_dones: bool) -> None:
    rng = np.random.default_rng(0)
    steps, envs = 12, 3
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    values = rng.normal(size=(steps, envs)).astype(np.float32)
    last_values = rng.normal(size=envs).astype(np.float32)
    dones = rng.random((steps, envs)) < 0.2 if with_dones else np.zeros((steps, envs), bool)
    if with_dones:
        assert dones.any()
    adv, ret = gae(rewards, values, dones, last_values, gamma=0.95, lam=1.0)
    expected = discounted_returns(rewards, dones, last_values, 0.95)
    np.testing.assert_allclose(ret, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(adv, expected - values, rtol=1e-4, atol=1e-4)


def test_lambda_zero_is_the_td_error() -> None:
    rng = np.random.default_rng(1)
    steps, envs = 10, 4
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    values = rng.normal(size=(steps, envs)).astype(np.float32)
    last_values = rng.normal(size=envs).astype(np.float32)
    dones = rng.random((steps, envs)) < 0.3
    adv, _ = gae(rewards, values, dones, last_values, gamma=0.9, lam=0.0)
    next_values = np.concatenate([values[1:], last_values[None]], axis=0)
    td = rewards + 0.9 * next_values * (1.0 - dones) - values
    np.testing.assert_allclose(adv, td, rtol=1e-5, atol=1e-6)


def test_envs_are_independent_columns() -> None:
    # env 0: rewards 1, 2 with no done, bootstrap 10; env 1: reward 3 then a done
    rewards = np.array([[1, 3], [2, 0]], np.float32)
    values = np.array([[0.5, 1.0], [0.25, 2.0]], np.float32)
    dones = np.array([[0, 0], [0, 1]], np.bool_)
    last_values = np.array([10.0, -50.0], np.float32)
    adv, _ = gae(rewards, values, dones, last_values, gamma=0.5, lam=0.5)
    # env 0: t=1 delta = 2 + 5 - 0.25 = 6.75; t=0 delta = 1 + 0.125 - 0.5 = 0.625,
    #        A0 = 0.625 + 0.25 * 6.75 = 2.3125
    # env 1: t=1 delta = 0 - 2 = -2 (done: -50 ignored); t=0 delta = 3 + 1 - 1 = 3,
    #        A0 = 3 + 0.25 * -2 = 2.5
    np.testing.assert_allclose(adv, [[2.3125, 2.5], [6.75, -2.0]])
    for e in range(2):
        one, _ = gae(rewards[:, e:e + 1], values[:, e:e + 1], dones[:, e:e + 1],
                     last_values[e:e + 1], gamma=0.5, lam=0.5)
        np.testing.assert_array_equal(one[:, 0], adv[:, e])


def test_done_in_the_middle_resets() -> None:
    # an episode ends at t=1; a new one runs t=2..3 and is bootstrapped with 4
    rewards, values = col(1, 1, 1, 1), col(0, 0, 0, 0)
    dones = flags(0, 1, 0, 0)
    last_values = np.array([4.0], np.float32)
    adv, _ = gae(rewards, values, dones, last_values, gamma=0.5, lam=1.0)
    # t=3: 1 + 0.5*4 = 3; t=2: 1 + 0.5*3 = 2.5; t=1: 1 (done); t=0: 1 + 0.5*1 = 1.5
    np.testing.assert_allclose(adv[:, 0], [1.5, 1.0, 2.5, 3.0])
    # what happens after the done does not leak back into the first episode
    rewards2 = col(1, 1, 100, -100)
    adv2, _ = gae(rewards2, values, dones, np.array([1e6], np.float32), gamma=0.5, lam=1.0)
    np.testing.assert_array_equal(adv2[:2], adv[:2])
    assert not np.allclose(adv2[2:], adv[2:])
