"""The PPO update on small fixed rollouts, the adaptive KL rule, and the
errors for environments the workload cannot handle."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Normal, kl_divergence

from minions.config import WorkloadConfig
from minions.errors import WorkloadError
from minions.workload.envs import describe, make_vector_env
from minions.workload.gae import gae
from minions.workload.policy import ActorCritic
from minions.workload.ppo import adapt_kl_coef, make_optimizer, ppo_update
from minions.workload.rollout import sample

HIDDEN = (64, 64)


def config(**overrides: object) -> WorkloadConfig:
    values: dict[str, object] = dict(hidden_sizes=HIDDEN, minibatch_size=128, epochs=4,
                                     learning_rate=1e-3)
    values.update(overrides)
    return WorkloadConfig(**values)  # type: ignore[arg-type]


def fresh(env_id: str, seed: int = 0) -> ActorCritic:
    torch.manual_seed(seed)
    return ActorCritic(describe(env_id), HIDDEN)


@pytest.fixture(scope="module")
def cartpole() -> tuple[ActorCritic, dict[str, np.ndarray]]:
    """A policy and the 8 x 64 CartPole rollout it sampled (512 transitions)."""
    model = fresh("CartPole-v1")
    envs = make_vector_env("CartPole-v1", 8)
    rollout = sample(model, envs, 64, 0.99, seed=0)
    envs.close()
    assert rollout.env_steps == 512
    return model, rollout.arrays


@pytest.fixture(scope="module")
def pendulum() -> tuple[ActorCritic, dict[str, np.ndarray]]:
    """A Box-action policy and its 4 x 64 Pendulum rollout."""
    info = describe("Pendulum-v1")
    model = fresh("Pendulum-v1")
    envs = make_vector_env("Pendulum-v1", 4)
    rollout = sample(model, envs, 64, 0.99, seed=0, action_low=info.action_low,
                     action_high=info.action_high)
    envs.close()
    return model, rollout.arrays


def batch(arrays: dict[str, np.ndarray], cfg: WorkloadConfig) -> tuple[torch.Tensor, ...]:
    adv, ret = gae(arrays["rewards"], arrays["values"], arrays["dones"], arrays["last_values"],
                   cfg.gamma, cfg.gae_lambda)
    obs = torch.from_numpy(arrays["obs"].reshape(-1, *arrays["obs"].shape[2:]))
    actions = torch.from_numpy(arrays["actions"].reshape(-1, *arrays["actions"].shape[2:]))
    logp = torch.from_numpy(arrays["logp"].reshape(-1))
    return obs, actions, logp, torch.from_numpy(adv.reshape(-1)), torch.from_numpy(ret.reshape(-1))


def surrogate_and_value_loss(model: ActorCritic, arrays: dict[str, np.ndarray],
                             cfg: WorkloadConfig) -> tuple[float, float]:
    """mean(ratio * normalised advantage) and the value loss on the whole batch."""
    obs, actions, old_logp, adv, ret = batch(arrays, cfg)
    with torch.no_grad():
        logp, _, values, _ = model.evaluate(obs, actions)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = float(((logp - old_logp).exp() * adv).mean())
    return surrogate, float(0.5 * (values - ret).square().mean())


def test_update_improves_the_objective_and_changes_the_policy(cartpole) -> None:  # type: ignore[no-untyped-def]
    base, arrays = cartpole
    model = copy.deepcopy(base)
    cfg = config()
    opt = make_optimizer(model, cfg)
    surrogate0, value_loss0 = surrogate_and_value_loss(model, arrays, cfg)
    assert abs(surrogate0) < 1e-3  # ratio 1 and mean-zero advantages before the update

    stats = ppo_update(model, opt, arrays, cfg, kl_coef=0.0, seed=0)

    surrogate1, value_loss1 = surrogate_and_value_loss(model, arrays, cfg)
    assert surrogate1 > surrogate0 + 1e-3
    assert value_loss1 < 0.97 * value_loss0  # 16 clipped Adam steps toward fixed targets
    assert stats.samples == 512
    assert stats.kl > 0
    assert stats.approx_kl >= 0
    assert 0.0 <= stats.clip_fraction <= 1.0
    assert all(math.isfinite(v) for v in (stats.loss, stats.policy_loss, stats.value_loss,
                                          stats.entropy, stats.explained_variance))
    assert 0 < stats.entropy <= math.log(2) + 1e-6
    assert stats.kl_coef == 0.0  # the adaptive rule keeps a zero coefficient at zero
    assert stats.learn_seconds > 0
    changed = [not torch.equal(a, b) for a, b in zip(base.parameters(), model.parameters(),
                                                     strict=True)]
    assert all(changed)


def test_a_shared_cnn_trunk_update_improves_the_objective_and_trains_the_trunk() -> None:
    torch.manual_seed(0)
    base = ActorCritic(describe("ALE/Pong-v5"), (), shared_trunk=True)
    envs = make_vector_env("ALE/Pong-v5", 2)
    arrays = dict(sample(base, envs, 32, 0.99, seed=0).arrays)
    envs.close()
    # Pong scores nothing in 32 frames: fixed random rewards give the critic targets
    arrays["rewards"] = np.random.default_rng(0).standard_normal((32, 2)).astype(np.float32)
    cfg = config(shared_trunk=True, minibatch_size=16, learning_rate=2.5e-4)
    model = copy.deepcopy(base)
    surrogate0, value_loss0 = surrogate_and_value_loss(model, arrays, cfg)

    stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, kl_coef=0.0, seed=0)

    surrogate1, value_loss1 = surrogate_and_value_loss(model, arrays, cfg)
    assert surrogate1 > surrogate0 + 1e-3
    assert value_loss1 < 0.97 * value_loss0
    assert stats.samples == 64 and stats.kl > 0 and math.isfinite(stats.loss)
    before, after = (dict(m.named_parameters()) for m in (base, model))
    for part in ("trunk", "actor", "critic"):
        names = [name for name in before if name.startswith(part + ".")]
        assert names and all(not torch.equal(before[n], after[n]) for n in names), part


def test_update_is_deterministic_given_its_seed(cartpole) -> None:  # type: ignore[no-untyped-def]
    base, arrays = cartpole
    cfg = config(epochs=2)
    results = []
    for seed in (3, 3, 4):
        model = copy.deepcopy(base)
        stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, 0.0, seed=seed)
        results.append((stats.loss, [p.detach().clone() for p in model.parameters()]))
    assert results[0][0] == results[1][0]
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1], strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(results[0][1], results[2][1], strict=True))


def test_the_between_epochs_hook_runs_between_epochs_and_changes_nothing(cartpole) -> None:  # type: ignore[no-untyped-def]
    """The runtime re-fits its threads there: the update must be the same with it."""
    base, arrays = cartpole
    cfg = config(epochs=3)
    calls: list[int] = []
    hooked, plain = copy.deepcopy(base), copy.deepcopy(base)
    with_hook = ppo_update(hooked, make_optimizer(hooked, cfg), arrays, cfg, 0.0, seed=5,
                           between_epochs=lambda: calls.append(len(calls)))
    without = ppo_update(plain, make_optimizer(plain, cfg), arrays, cfg, 0.0, seed=5)
    assert calls == [0, 1]  # after epochs 1 and 2, not after the last
    assert with_hook.loss == without.loss
    assert all(torch.equal(a, b) for a, b in zip(hooked.parameters(), plain.parameters(),
                                                 strict=True))


def test_clip_fraction_is_a_fraction(cartpole) -> None:  # type: ignore[no-untyped-def]
    base, arrays = cartpole
    fractions = {}
    for clip in (1e-4, 0.2, 10.0):
        model = copy.deepcopy(base)
        cfg = config(clip_coef=clip, learning_rate=3e-3)
        stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, 0.0, seed=0)
        assert 0.0 <= stats.clip_fraction <= 1.0
        fractions[clip] = stats.clip_fraction
    assert fractions[10.0] == 0.0  # no ratio moves by 1000 %
    assert fractions[1e-4] > 0.5  # nearly every ratio moves off 1 after the first minibatch
    assert fractions[1e-4] >= fractions[0.2] >= fractions[10.0]


def test_reported_kl_is_kl_of_new_from_old_categorical(cartpole) -> None:  # type: ignore[no-untyped-def]
    base, arrays = cartpole
    model = copy.deepcopy(base)
    cfg = config(learning_rate=3e-3)
    stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, 0.0, seed=0)
    obs = torch.from_numpy(arrays["obs"].reshape(-1, 4))
    with torch.no_grad():
        new, old = Categorical(logits=model.actor(obs)), Categorical(logits=base.actor(obs))
        expected = float(kl_divergence(new, old).mean())
    assert stats.kl == pytest.approx(expected, rel=1e-4, abs=1e-7)
    assert stats.kl > 1e-5


def test_box_update_with_kl_penalty(pendulum) -> None:  # type: ignore[no-untyped-def]
    base, arrays = pendulum
    cfg = config(minibatch_size=64, learning_rate=3e-3, kl_coef=0.2, kl_target=1e-6)
    model = copy.deepcopy(base)
    stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, kl_coef=0.2, seed=0)
    assert not torch.equal(model.log_std, base.log_std)  # the std is learnt too
    obs = torch.from_numpy(arrays["obs"].reshape(-1, 3))
    with torch.no_grad():
        new = Normal(model.actor(obs), model.log_std.exp())
        old = Normal(base.actor(obs), base.log_std.exp())
        expected = float(kl_divergence(new, old).sum(-1).mean())
    # KL(new || old) with the *old* log std on the old side (not the updated one)
    assert stats.kl == pytest.approx(expected, rel=1e-4, abs=1e-7)
    assert stats.kl > 2 * cfg.kl_target
    assert stats.kl_coef == pytest.approx(0.3)  # raised by the adaptive rule
    assert 0.0 <= stats.clip_fraction <= 1.0

    # the penalty is part of the loss: without it the same update lands elsewhere
    plain = copy.deepcopy(base)
    ppo_update(plain, make_optimizer(plain, cfg), arrays, cfg, kl_coef=0.0, seed=0)
    assert not torch.equal(plain.actor[0].weight, model.actor[0].weight)


@pytest.mark.parametrize(
    ("kl", "expected"),
    [
        (0.05, 0.3),    # above 2 x target: x 1.5
        (0.0201, 0.3),
        (0.02, 0.2),    # on the bound: kept
        (0.01, 0.2),
        (0.005, 0.2),   # on the lower bound: kept
        (0.0049, 0.1),  # below target / 2: x 0.5
        (0.0, 0.1),
    ],
)
def test_adapt_kl_coef(kl: float, expected: float) -> None:
    assert adapt_kl_coef(0.2, kl, 0.01) == pytest.approx(expected)


def test_adapt_kl_coef_zero_stays_zero() -> None:
    assert adapt_kl_coef(0.0, 1.0, 0.01) == 0.0
    assert adapt_kl_coef(0.0, 0.0, 0.01) == 0.0


def test_update_reports_the_adapted_coefficient(cartpole) -> None:  # type: ignore[no-untyped-def]
    base, arrays = cartpole
    for target, expected in ((1e-7, 0.75), (100.0, 0.25)):
        model = copy.deepcopy(base)
        cfg = config(epochs=1, kl_target=target)
        stats = ppo_update(model, make_optimizer(model, cfg), arrays, cfg, kl_coef=0.5, seed=0)
        assert stats.kl_coef == pytest.approx(expected)
        assert stats.kl_coef == adapt_kl_coef(0.5, stats.kl, target)


# ----------------------------------------------------------------------------- bad envs


class _Toy(gym.Env):  # type: ignore[type-arg]
    def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):  # type: ignore[no-untyped-def]
        return self.observation_space.sample(), 0.0, True, False, {}


class MultiDiscreteActions(_Toy):
    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.MultiDiscrete([2, 3])


class TupleActions(_Toy):
    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Tuple((gym.spaces.Discrete(2), gym.spaces.Discrete(2)))


class DictObservations(_Toy):
    observation_space = gym.spaces.Dict({"pos": gym.spaces.Box(-1.0, 1.0, (2,), np.float32)})
    action_space = gym.spaces.Discrete(2)


class ImageObservations(_Toy):
    observation_space = gym.spaces.Box(0.0, 1.0, (4, 4), np.float32)
    action_space = gym.spaces.Discrete(2)


TOYS = {
    "MinionsTest/MultiDiscrete-v0": (MultiDiscreteActions, "action space MultiDiscrete"),
    "MinionsTest/TupleActions-v0": (TupleActions, "action space Tuple"),
    "MinionsTest/DictObs-v0": (DictObservations, "observation space Dict"),
    "MinionsTest/ImageObs-v0": (ImageObservations, "flat Box"),
}


@pytest.fixture(scope="module")
def toy_envs() -> Iterator[None]:
    for env_id, (cls, _) in TOYS.items():
        gym.register(id=env_id, entry_point=cls)
    yield
    for env_id in TOYS:
        gym.registry.pop(env_id, None)


@pytest.mark.parametrize("env_id", list(TOYS))
def test_unsupported_spaces_raise_workload_error(toy_envs: None, env_id: str) -> None:
    naming = TOYS[env_id][1]
    with pytest.raises(WorkloadError, match=naming) as info:
        describe(env_id)
    assert env_id in str(info.value)
    with pytest.raises(WorkloadError, match=naming):
        make_vector_env(env_id, 2)


def test_unknown_env_id_raises_workload_error() -> None:
    with pytest.raises(WorkloadError, match="NoSuchEnv-v0") as info:
        describe("NoSuchEnv-v0")
    assert "unknown environment id" in str(info.value)
    with pytest.raises(WorkloadError, match="NoSuchEnv-v0"):
        make_vector_env("NoSuchEnv-v0", 2)
