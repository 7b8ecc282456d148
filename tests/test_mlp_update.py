"""The numpy minibatch steps (minions.workload.mlp_update) against torch autograd's.

Real rollouts of CartPole (softmax actions) and Pendulum (Gaussian actions);
the old log-probabilities and distribution parameters are moved off the
current policy's so the clip, the KL penalty and every branch of the
derivatives are exercised.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from minions.config import WorkloadConfig
from minions.workload.envs import describe, make_vector_env
from minions.workload.flat_adam import FlatAdam
from minions.workload.mlp_update import MlpMinibatches
from minions.workload.policy import ActorCritic
from minions.workload.ppo import TorchMinibatches, make_optimizer, ppo_update
from minions.workload.rollout import sample


def rollout_of(env_id: str, normalize_obs: bool) -> tuple[ActorCritic, dict[str, np.ndarray]]:
    info = describe(env_id)
    torch.manual_seed(0)
    model = ActorCritic(info, (32, 16), normalize_obs=normalize_obs, log_std_init=-0.3)
    if normalize_obs:  # statistics that are not the identity
        model.obs_mean.uniform_(-0.5, 0.5)
        model.obs_var.uniform_(0.2, 3.0)
    envs = make_vector_env(env_id, 4)
    rollout = sample(model, envs, 64, 0.99, seed=0, action_low=info.action_low,
                     action_high=info.action_high)
    envs.close()
    return model, rollout.arrays


CASES = {
    "gaussian": ("Pendulum-v1", False, {}, 0.0),
    "gaussian, normalised obs, entropy, KL": ("Pendulum-v1", True, {"ent_coef": 0.01}, 0.3),
    "softmax": ("CartPole-v1", False, {}, 0.0),
    "softmax, entropy, KL, tight clip": ("CartPole-v1", True,
                                         {"ent_coef": 0.01, "clip_coef": 0.05}, 0.3),
}


def one_step(kind: type, model: ActorCritic, arrays: dict[str, np.ndarray],
             cfg: WorkloadConfig, kl_coef: float) -> tuple[np.ndarray, object, tuple[float, ...]]:
    """(the gradient of one step on the whole batch, the steps' object, its report)."""
    obs = torch.from_numpy(arrays["obs"].reshape(-1, arrays["obs"].shape[-1]))
    n = obs.shape[0]
    actions = torch.from_numpy(arrays["actions"].reshape(n, *arrays["actions"].shape[2:]))
    rng = np.random.default_rng(1)  # old log-probabilities and params off the current ones
    logp = torch.from_numpy(arrays["logp"].reshape(-1)
                            + rng.normal(0, 0.3, n).astype(np.float32))
    advantages = torch.from_numpy(rng.standard_normal(n).astype(np.float32))
    returns = torch.from_numpy(rng.standard_normal(n).astype(np.float32))
    with torch.no_grad():
        old_params = model.dist_params(obs) + torch.from_numpy(
            rng.normal(0, 0.2, (n, model.action_dim)).astype(np.float32))
    old_log_std = None if model.discrete else model.log_std.detach() + 0.1
    optimizer = make_optimizer(model, cfg)
    with FlatAdam(model, optimizer) as flat:
        steps = kind(model, flat, obs, cfg, kl_coef, old_log_std)
        steps.epoch(torch.arange(n), actions, logp, advantages, returns,
                    old_params if kl_coef else None)
        steps.step(slice(0, n), report=True)
        grad = flat.grad.numpy().copy()  # the clip is off: the raw gradient
    return grad, steps, steps.last()


@pytest.mark.parametrize("case", list(CASES))
def test_one_step_has_torch_autograd_gradient_and_report(case: str) -> None:
    env_id, normalize, overrides, kl_coef = CASES[case]
    model, arrays = rollout_of(env_id, normalize)
    cfg = dataclasses.replace(WorkloadConfig(env_id=env_id, normalize_obs=normalize,
                                             hidden_sizes=(32, 16), max_grad_norm=1e9),
                              **overrides)
    torch_grad, torch_steps, torch_report = one_step(TorchMinibatches, copy.deepcopy(model),
                                                     arrays, cfg, kl_coef)
    numpy_grad, numpy_steps, numpy_report = one_step(MlpMinibatches, copy.deepcopy(model),
                                                     arrays, cfg, kl_coef)
    assert np.abs(torch_grad).max() > 1e-3  # a gradient worth comparing
    np.testing.assert_allclose(numpy_grad, torch_grad, rtol=1e-4,
                               atol=1e-6 * np.abs(torch_grad).max())
    np.testing.assert_allclose(numpy_report, torch_report, rtol=1e-5, atol=1e-7)
    assert 0 < numpy_steps.clipped == torch_steps.clipped < len(arrays["logp"].reshape(-1))


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "CartPole-v1"])
def test_a_whole_update_is_the_torch_update(env_id: str) -> None:
    model, arrays = rollout_of(env_id, True)
    cfg = WorkloadConfig(env_id=env_id, normalize_obs=True, hidden_sizes=(32, 16),
                         minibatch_size=64, epochs=3, learning_rate=1e-3, kl_coef=0.2)
    results = []
    for numpy_update in (True, False):
        run = copy.deepcopy(model)
        optimizer = make_optimizer(run, cfg)
        stats = ppo_update(run, optimizer, arrays, dataclasses.replace(
            cfg, numpy_update=numpy_update), kl_coef=0.2, seed=3)
        moments = [optimizer.state[p]["exp_avg_sq"] for p in run.parameters()]
        results.append((stats, [p.detach().clone() for p in run.parameters()], moments))
    (mine, my_params, my_moments), (theirs, their_params, their_moments) = results
    assert not torch.equal(my_params[0], model.actor[0].weight)  # it did update
    for a, b in zip(my_params + my_moments, their_params + their_moments, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    for field in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "kl"):
        assert getattr(mine, field) == pytest.approx(getattr(theirs, field), rel=1e-3, abs=1e-6)
    assert mine.clip_fraction == pytest.approx(theirs.clip_fraction, abs=0.01)


def test_a_cnn_is_refused() -> None:
    model = ActorCritic(describe("ALE/Pong-v5"), ())
    optimizer = make_optimizer(model, WorkloadConfig())
    with FlatAdam(model, optimizer) as flat, pytest.raises(TypeError, match="CNN"):
        MlpMinibatches(model, flat, torch.zeros(1, 4, 84, 84, dtype=torch.uint8),
                       WorkloadConfig(), 0.0, None)
