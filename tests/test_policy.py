"""ActorCritic's hand-written distributions against torch.distributions, the
actor's sampler (minions.workload.rollout.sample) against them, and the weight
and optimizer round-trips of minions.workload.state."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Normal, kl_divergence

from minions.config import WorkloadConfig
from minions.errors import WireError
from minions.workload.envs import SpaceInfo
from minions.workload.policy import ActorCritic, mlp
from minions.workload.ppo import make_optimizer
from minions.workload.rollout import Rollout, sample
from minions.workload.state import (
    load_optimizer,
    load_weights,
    optimizer_to_arrays,
    weights_to_arrays,
)

HIDDEN = (32, 32)
DISCRETE = SpaceInfo(obs_shape=(4,), discrete=True, action_dim=3)
BOX = SpaceInfo(
    obs_shape=(5,), discrete=False, action_dim=2,
    action_low=-np.ones(2, np.float32), action_high=np.ones(2, np.float32),
)


def make(space: SpaceInfo, seed: int = 0) -> ActorCritic:
    torch.manual_seed(seed)
    model = ActorCritic(space, HIDDEN)
    # the actor's last layer starts near zero (gain 0.01): spread it out so the
    # distributions are far from uniform and the checks below mean something
    with torch.no_grad():
        last = model.actor[-1]
        last.weight.normal_(0.0, 1.0)
        last.bias.normal_(0.0, 0.5)
        if not space.discrete:
            model.log_std.copy_(torch.tensor([-0.5, 0.3]))
    return model


def obs_for(space: SpaceInfo, n: int = 64, seed: int = 1) -> torch.Tensor:
    return torch.randn((n, *space.obs_shape), generator=torch.Generator().manual_seed(seed))


def test_discrete_logp_entropy_kl_match_categorical() -> None:
    model = make(DISCRETE)
    g = torch.Generator().manual_seed(2)
    p, q = torch.randn(50, 3, generator=g) * 2, torch.randn(50, 3, generator=g) * 2
    actions = torch.randint(0, 3, (50,), generator=g)
    logp, entropy = model.logp_entropy(p, actions)
    ref = Categorical(logits=p)
    torch.testing.assert_close(logp, ref.log_prob(actions))
    torch.testing.assert_close(entropy, ref.entropy())
    kl = model.kl(p, q)
    torch.testing.assert_close(kl, kl_divergence(Categorical(logits=p), Categorical(logits=q)))
    assert (kl > 0).all()
    torch.testing.assert_close(model.kl(p, p), torch.zeros(50), atol=1e-6, rtol=0)


def test_box_logp_entropy_kl_match_normal() -> None:
    model = make(BOX)
    g = torch.Generator().manual_seed(3)
    means = torch.randn(40, 2, generator=g)
    actions = torch.randn(40, 2, generator=g) * 2
    std = model.log_std.detach().exp()
    logp, entropy = model.logp_entropy(means, actions)
    ref = Normal(means, std)
    torch.testing.assert_close(logp, ref.log_prob(actions).sum(-1))
    torch.testing.assert_close(entropy, ref.entropy().sum(-1))
    assert entropy.shape == (40,)

    # KL between policies with different log stds (old vs new), both directions
    other_means = torch.randn(40, 2, generator=g)
    other_log_std = torch.tensor([0.2, -0.7])
    expected = kl_divergence(Normal(means, other_log_std.exp()), Normal(other_means, std)).sum(-1)
    got = model.kl(means, other_means, p_log_std=other_log_std)
    torch.testing.assert_close(got, expected)
    expected_rev = kl_divergence(Normal(other_means, std), Normal(means, other_log_std.exp()))
    torch.testing.assert_close(model.kl(other_means, means, q_log_std=other_log_std),
                               expected_rev.sum(-1))
    # with no log stds given, both sides use the policy's own
    torch.testing.assert_close(model.kl(means, other_means),
                               kl_divergence(Normal(means, std), Normal(other_means, std)).sum(-1))


class FixedObsEnvs:
    """A vector env that shows the same observations at every step: reward 0, no ends."""

    def __init__(self, obs: torch.Tensor) -> None:
        self.obs = obs.numpy().copy()

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, object]]:
        return self.obs.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, ...]:
        n = len(self.obs)
        return self.obs.copy(), np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool), {}


def sampled(model: ActorCritic, space: SpaceInfo, obs: torch.Tensor, steps: int = 1,
            seed: int = 0) -> Rollout:
    """What an actor samples from `model` seeing `obs` for `steps` steps."""
    return sample(model, FixedObsEnvs(obs), steps, 0.99, seed, space.action_low,
                  space.action_high)


def test_discrete_sample_shapes_and_logp_match_evaluate() -> None:
    model = make(DISCRETE)
    obs = obs_for(DISCRETE)
    arrays = sampled(model, DISCRETE, obs, steps=2, seed=4).arrays
    assert arrays["actions"].shape == (2, 64) and arrays["actions"].dtype == np.int64
    assert arrays["logp"].shape == (2, 64) and arrays["values"].shape == (2, 64)
    actions = torch.from_numpy(arrays["actions"][0])
    assert ((actions >= 0) & (actions < 3)).all()
    new_logp, entropy, new_values, params = model.evaluate(obs, actions)
    assert params.shape == (64, 3) and entropy.shape == (64,)
    torch.testing.assert_close(new_logp.detach(), torch.from_numpy(arrays["logp"][0]))
    torch.testing.assert_close(new_values.detach(), torch.from_numpy(arrays["values"][0]))
    assert new_logp.requires_grad  # evaluate is what the learner differentiates


def test_discrete_sample_draws_from_the_policy() -> None:
    model = make(DISCRETE)
    obs = obs_for(DISCRETE, n=1).repeat(200, 1)
    actions = sampled(model, DISCRETE, obs, steps=100, seed=5).arrays["actions"]
    freq = np.bincount(actions.reshape(-1), minlength=3) / actions.size
    probs = torch.softmax(model.dist_params(obs[:1]).detach(), -1)[0].numpy()
    np.testing.assert_allclose(freq, probs, atol=0.02, rtol=0)


def test_box_sample_shapes_and_logp_match_evaluate() -> None:
    model = make(BOX)
    obs = obs_for(BOX)
    arrays = sampled(model, BOX, obs, steps=2, seed=6).arrays
    assert arrays["actions"].shape == (2, 64, 2) and arrays["actions"].dtype == np.float32
    assert arrays["logp"].shape == (2, 64) and arrays["values"].shape == (2, 64)
    actions = torch.from_numpy(arrays["actions"][0])
    new_logp, _, new_values, means = model.evaluate(obs, actions)
    logp = torch.from_numpy(arrays["logp"][0])
    torch.testing.assert_close(new_logp.detach(), logp)
    torch.testing.assert_close(new_values.detach(), torch.from_numpy(arrays["values"][0]))
    ref = Normal(means.detach(), model.log_std.detach().exp()).log_prob(actions).sum(-1)
    torch.testing.assert_close(logp, ref)
    # the samples spread by the policy's std around its means
    z = (actions - means.detach()) / model.log_std.detach().exp()
    assert 0.7 < float(z.std()) < 1.3


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "normalised"])
def test_numpy_dist_params_agree_with_torch(space: SpaceInfo, normalize: bool) -> None:
    """The actor's step loop runs the MLP in numpy; it must be the same function."""
    torch.manual_seed(3)
    model = make(space)
    model.normalize_obs = normalize
    with torch.no_grad():
        model.obs_mean.copy_(torch.randn(model.obs_mean.shape))
        model.obs_var.copy_(torch.rand(model.obs_var.shape) * 4 + 0.01)
    forward = model.numpy_dist_params()
    assert forward is not None
    obs = obs_for(space, n=32) * 6  # some beyond the normalised clip
    with torch.no_grad():
        expected = model.dist_params(obs).numpy()
    got = forward(obs.numpy())
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    # a copy of the weights as they were: a later update does not reach it
    with torch.no_grad():
        model.actor[0].bias.add_(1.0)
    np.testing.assert_array_equal(forward(obs.numpy()), got)


def test_mlp_is_tanh_between_orthogonal_layers_with_the_output_gain() -> None:
    torch.manual_seed(0)
    net = mlp(6, (16, 16), 4, out_gain=0.01)
    assert [type(m) for m in net] == [torch.nn.Linear, torch.nn.Tanh] * 2 + [torch.nn.Linear]
    first, last = net[0], net[-1]
    assert isinstance(first, torch.nn.Linear) and isinstance(last, torch.nn.Linear)
    # orthogonal rows scaled by the gain: W W^T = gain^2 I (4 outputs <= 16 inputs)
    torch.testing.assert_close(last.weight @ last.weight.T, 1e-4 * torch.eye(4))
    torch.testing.assert_close(first.weight.T @ first.weight, 2.0 * torch.eye(6))
    assert not last.bias.any() and not first.bias.any()


def _update(model: ActorCritic, opt: torch.optim.Optimizer, obs: torch.Tensor,
            actions: torch.Tensor) -> None:
    logp, entropy, values, _ = model.evaluate(obs, actions)
    loss = -(logp * torch.linspace(-1, 1, len(obs))).mean() + values.square().mean()
    loss = loss - 0.01 * entropy.mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


@pytest.mark.parametrize("space", [DISCRETE, BOX], ids=["discrete", "box"])
def test_state_round_trip_reproduces_the_next_update(space: SpaceInfo) -> None:
    cfg = WorkloadConfig(hidden_sizes=HIDDEN)
    obs = obs_for(space, n=32)
    actions = torch.from_numpy(sampled(make(space), space, obs, seed=7).arrays["actions"][0])

    source = make(space, seed=0)
    source_opt = torch.optim.Adam(source.parameters(), lr=cfg.learning_rate)
    for _ in range(3):  # give Adam non-trivial moments and a step count
        _update(source, source_opt, obs, actions)
    weights = weights_to_arrays(source)
    moments = optimizer_to_arrays(source, source_opt)
    assert all(isinstance(v, np.ndarray) for v in [*weights.values(), *moments.values()])
    assert float(moments["actor.0.weight/step"]) == 3.0

    target = make(space, seed=99)  # different weights before loading
    target_opt = torch.optim.Adam(target.parameters(), lr=cfg.learning_rate)
    load_weights(target, weights)
    load_optimizer(target, target_opt, moments)
    for (name, a), b in zip(source.state_dict().items(), target.state_dict().values(),
                            strict=True):
        assert torch.equal(a, b), name

    # a fresh optimizer (no moments) takes a different step from the same weights
    fresh = make(space, seed=99)
    fresh_opt = torch.optim.Adam(fresh.parameters(), lr=cfg.learning_rate)
    load_weights(fresh, weights)

    _update(source, source_opt, obs, actions)
    _update(target, target_opt, obs, actions)
    _update(fresh, fresh_opt, obs, actions)
    for (name, a), b, c in zip(source.state_dict().items(), target.state_dict().values(),
                               fresh.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
        if name == "actor.0.weight":
            assert not torch.equal(a, c)
    # the arrays are copies: later updates do not change what was saved
    assert not np.array_equal(weights["actor.0.weight"],
                              source.state_dict()["actor.0.weight"].numpy())


def test_load_weights_refuses_a_different_policy() -> None:
    weights = weights_to_arrays(make(DISCRETE))
    with pytest.raises(WireError, match=r"1 missing \(e.g. 'log_std'\).*wrong shape"):
        load_weights(make(BOX), weights)


def test_load_optimizer_refuses_unknown_state() -> None:
    model = make(DISCRETE)
    opt = make_optimizer(model, WorkloadConfig(hidden_sizes=HIDDEN))
    with pytest.raises(WireError, match="1 unexpected"):
        load_optimizer(model, opt, {"nope.weight/exp_avg": np.zeros(3, np.float32)})
