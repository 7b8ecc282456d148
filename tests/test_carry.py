"""Episodes carried across rounds (minions.workload.carry): exact, checked, on the wire."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from minions import serde
from minions.config import WorkloadConfig
from minions.errors import WireError
from minions.protocol import SampleResult, SampleStats, SampleTask
from minions.runtime.functions import ActorFunction
from minions.workload import carry
from minions.workload.envs import make_vector_env, space_info
from minions.workload.policy import ActorCritic
from minions.workload.rollout import sample

EPISODE = 50


class CountingEnv(gym.Env[np.ndarray, int]):
    """One reward a step; the TimeLimit around it ends each episode at EPISODE steps.
    Its state is the step count, carried through minions_state / minions_restore."""

    observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self) -> None:
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        return self._obs(), 1.0, False, False, {}

    def _obs(self) -> np.ndarray:
        return np.array([self.t / EPISODE], np.float32)

    def minions_state(self) -> dict[str, np.ndarray]:
        return {"t": np.array(self.t, np.int64)}

    def minions_restore(self, state: dict[str, np.ndarray]) -> None:
        if not 0 <= int(state["t"]) < EPISODE:
            raise ValueError(f"t {int(state['t'])} is outside 0..{EPISODE - 1}")
        self.t = int(state["t"])


def counting_envs(n: int) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.TimeLimit(CountingEnv(), EPISODE) for _ in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def through_the_wire(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`state` as the driver gets it and sends it on: chunked, compressed, reassembled."""
    return serde.assemble(serde.arrays_to_chunks(state))


def _step_all(envs: gym.vector.SyncVectorEnv, actions: np.ndarray
              ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    out = []
    for action in actions:
        obs, reward, terminated, truncated, _ = envs.step(action)
        out.append((obs.copy(), np.array(reward), terminated | truncated))
    return out


def _actions(envs: gym.vector.SyncVectorEnv, steps: int, seed: int) -> np.ndarray:
    space = envs.single_action_space
    rng = np.random.default_rng(seed)
    if isinstance(space, gym.spaces.Discrete):
        return rng.integers(0, int(space.n), (steps, envs.num_envs))
    return rng.uniform(space.low, space.high, (steps, envs.num_envs, *space.shape))


@pytest.mark.parametrize(("env_id", "before", "after"), [
    ("CartPole-v1", 5, 40), ("Pendulum-v1", 20, 40), ("Hopper-v5", 10, 40),
    ("SpaceInvadersNoFrameskip-v4", 40, 60),
])
def test_a_restored_env_goes_on_exactly_as_the_original(env_id: str, before: int,
                                                         after: int) -> None:
    """Step two envs, carry their state through the wire into envs reset with another
    seed, and step both copies with the same actions: the same observations, rewards
    and episode ends, up to each env's first episode end (whose observation is the
    next episode's first: the resets draw from each side's own seed)."""
    original, copy = make_vector_env(env_id, 2), make_vector_env(env_id, 2)
    try:
        obs, _ = original.reset(seed=1)
        for step in _step_all(original, _actions(original, before, 0)):
            obs = step[0]
        returns, lengths = np.array([1.5, 2.5]), np.array([before, before])
        state = through_the_wire(carry.snapshot(original, obs, returns, lengths))
        assert state, f"{env_id} should be carried"
        fresh, _ = copy.reset(seed=99)
        got_obs, got_returns, got_lengths = carry.restore(copy, fresh, state)
        np.testing.assert_array_equal(got_obs, obs)
        np.testing.assert_array_equal(got_returns, returns)
        np.testing.assert_array_equal(got_lengths, lengths)
        actions = _actions(original, after, 1)
        want, got = _step_all(original, actions), _step_all(copy, actions)
        for env in range(2):
            compared = 0
            for (w_obs, w_rew, w_done), (g_obs, g_rew, g_done) in zip(want, got, strict=True):
                assert (g_rew[env], g_done[env]) == (w_rew[env], w_done[env])
                if w_done[env]:  # its observation is the next episode's first
                    break
                np.testing.assert_array_equal(g_obs[env], w_obs[env])
                compared += 1
            assert compared >= 5
    finally:
        original.close()
        copy.close()


def test_episodes_go_on_across_calls_and_report_their_whole_return() -> None:
    """Rounds of 20 steps of 50-step episodes: carried, the third call ends the first
    episodes (return 50 over 50 steps); not carried, no call ever ends one."""
    envs = counting_envs(2)
    policy = ActorCritic(space_info(envs.envs[0], "counting"), (8,), False)
    try:
        state, ended = None, []
        for call in range(3):
            rollout = sample(policy, envs, 20, 0.99, seed=call, start=state, carry=True)
            state = through_the_wire(rollout.env_state)
            ended.append(list(zip(rollout.episode_returns, rollout.episode_lengths, strict=True)))
        assert ended == [[], [], [(50.0, 50), (50.0, 50)]]
        assert not rollout.arrays["bootstrap"][:9].any()  # no round end cut an episode
        assert rollout.arrays["dones"][9].all()           # step 50 of both is a truncation
        for call in range(3):
            assert sample(policy, envs, 20, 0.99, seed=call).episode_returns == []
    finally:
        envs.close()


def test_the_actor_returns_and_takes_env_states_only_when_the_workload_says_so(
        in_process: None) -> None:
    cfg = WorkloadConfig(env_id="CartPole-v1", hidden_sizes=(8,))
    actor = ActorFunction()
    policy = ActorCritic(actor._vector_env(cfg.env_id, 2)[1], (8,), False)
    from minions.workload.state import weights_to_arrays
    weights = weights_to_arrays(policy)
    task = SampleTask(cfg, "h", weights, seed=3, num_envs=2, steps_per_env=8)
    assert actor.sample(task).env_state == {}
    carried = SampleTask(WorkloadConfig(env_id="CartPole-v1", hidden_sizes=(8,),
                                        continue_episodes=True), "h", weights, 3, 2, 8)
    state = actor.sample(carried).env_state
    assert sorted(state) == ["0/classic.state", "0/length", "0/obs", "0/return",
                             "0/time_limit.elapsed", "1/classic.state", "1/length", "1/obs",
                             "1/return", "1/time_limit.elapsed"]
    with pytest.raises(WireError, match="continue_episodes is off"):
        actor.sample(SampleTask(cfg, "h", weights, 3, 2, 8, env_state=state))
    carried.env_state = state
    assert actor.sample(carried).env_state.keys() == state.keys()
    actor.close()


def test_env_states_travel_in_sample_requests_and_replies() -> None:
    state = {"0/obs": np.arange(4, dtype=np.float64), "0/return": np.array(3.5),
             "0/length": np.array(7, np.int64), "0/ale.state": np.arange(9, dtype=np.uint8)}
    task = SampleTask(WorkloadConfig(), "h", None, 1, 1, 8, env_state=state)
    got = serde.sample_request_from_proto(serde.sample_request_to_proto(task), 1 << 24)
    assert got.env_state is not None
    assert {k: v.tolist() for k, v in got.env_state.items()} == \
        {k: v.tolist() for k, v in state.items()}
    assert serde.sample_request_from_proto(
        serde.sample_request_to_proto(SampleTask(WorkloadConfig(), "h", None, 1, 1, 8)),
        1 << 24).env_state is None
    result = SampleResult({"rewards": np.zeros((2, 1), np.float32)}, SampleStats(), state)
    back = serde.sample_result_from_stream(serde.sample_result_to_stream(result), 1 << 24)
    assert back.env_state.keys() == state.keys() and back.rollout.keys() == {"rewards"}


def _cartpole_state() -> tuple[gym.vector.SyncVectorEnv, np.ndarray, dict[str, np.ndarray]]:
    envs = make_vector_env("CartPole-v1", 2)
    obs, _ = envs.reset(seed=0)
    return envs, obs, carry.snapshot(envs, obs, np.zeros(2), np.zeros(2, np.int64))


def _with(name: str, value: np.ndarray) -> Callable[[dict[str, np.ndarray]], None]:
    return lambda state: state.__setitem__(name, value)


@pytest.mark.parametrize(("change", "message"), [
    (_with("2/obs", np.zeros(4, np.float32)), r"not named <env 0\.\.1>/<part> \(the call has "
                                              r"2 envs\)"),
    (_with("0/extra", np.zeros(1)), r"lacks \[\] and has 1 parts this env does not have"),
    (lambda s: s.pop("1/classic.state"), r"env 1 lacks \['classic.state'\]"),
    (_with("0/obs", np.zeros(5, np.float32)), r"0/obs is not shaped \(4,\) \(this env's\)"),
    (_with("0/obs", np.zeros(4, np.uint8)), r"0/obs is not float32 \(this env's\)"),
    (_with("0/classic.state", np.full(4, np.nan)), "classic.state holds NaN"),
    (_with("1/time_limit.elapsed", np.array(500, np.int64)), r"outside 0\.\.499"),
    (_with("0/length", np.array(-1, np.int64)), "length must be >= 0"),
], ids=["env index", "unknown part", "missing part", "shape", "dtype", "nan", "time limit",
        "length"])
def test_a_state_that_does_not_fit_the_env_is_refused(
        change: Callable[[dict[str, np.ndarray]], None], message: str) -> None:
    envs, obs, state = _cartpole_state()
    try:
        change(state)
        with pytest.raises(WireError, match=message):
            carry.restore(envs, obs, state)
    finally:
        envs.close()


def test_an_emulator_state_that_cannot_be_read_is_refused() -> None:
    envs = make_vector_env("SpaceInvadersNoFrameskip-v4", 1)
    try:
        obs, _ = envs.reset(seed=0)
        state = carry.snapshot(envs, obs, np.zeros(1), np.zeros(1, np.int64))
        state["0/ale.state"] = state["0/ale.state"][:100].copy()
        with pytest.raises(WireError, match="not an emulator state"):
            carry.restore(envs, obs, state)
    finally:
        envs.close()


def test_a_users_env_may_refuse_its_state() -> None:
    envs = counting_envs(1)
    try:
        obs, _ = envs.reset(seed=0)
        state = carry.snapshot(envs, obs, np.zeros(1), np.zeros(1, np.int64))
        state["0/user.t"] = np.array(99, np.int64)
        with pytest.raises(WireError, match=r"CountingEnv.minions_restore refused it "
                                            r"\(ValueError; the function's log has") as refused:
            carry.restore(envs, obs, state)
        assert "99" not in str(refused.value)  # the request's value is not echoed
    finally:
        envs.close()


class Unknown(gym.Wrapper[np.ndarray, int, np.ndarray, int]):
    """A wrapper minions knows nothing of: it may hold state, so it is not carried."""


def test_an_env_with_an_unknown_layer_is_not_carried_and_says_which() -> None:
    envs = gym.vector.SyncVectorEnv([lambda: Unknown(gym.make("CartPole-v1"))],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    try:
        obs, _ = envs.reset(seed=0)
        assert carry.unsupported(envs.envs[0]) == "Unknown"
        assert carry.snapshot(envs, obs, np.zeros(1), np.zeros(1, np.int64)) == {}
        _, _, state = _cartpole_state()
        with pytest.raises(WireError, match="its layer Unknown is not one"):
            carry.restore(envs, obs, {k: v for k, v in state.items() if k.startswith("0/")})
    finally:
        envs.close()
    inner = gym.wrappers.FrameStackObservation(gym.make("CartPole-v1"), 2)
    assert carry.unsupported(gym.wrappers.TimeLimit(inner, 10)) \
        == "FrameStackObservation (carried only as the outermost wrapper)"


def test_a_lost_life_ends_the_learners_return_but_not_the_game() -> None:
    """The same seeded rollout with and without terminal_on_life_loss: identical but for
    the extra dones at the steps that lost a life; the reported score is the whole
    game's either way."""
    envs = make_vector_env("BreakoutNoFrameskip-v4", 1)  # near-random games: 140-200 steps
    policy = ActorCritic(space_info(envs.envs[0], "atari"), (8,), False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one env's small forwards: a second thread only waits
    try:
        plain = sample(policy, envs, 300, 0.99, seed=4)
        lives = sample(policy, envs, 300, 0.99, seed=4, terminal_on_life_loss=True)
    finally:
        torch.set_num_threads(threads)
        envs.close()
    assert plain.episode_returns and lives.episode_returns == plain.episode_returns
    np.testing.assert_array_equal(lives.arrays["rewards"], plain.arrays["rewards"])
    extra = lives.arrays["dones"] & ~plain.arrays["dones"]
    assert not (plain.arrays["dones"] & ~lives.arrays["dones"]).any()
    assert extra.sum() >= 4 * len(plain.episode_returns)  # 5 lives a game: 4 lost before its end
