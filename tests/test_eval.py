"""minions.inference (load_policy, Policy.act), minions.evaluation (evaluate, videos)
and `minions eval`, on the trained CartPole fixture and on fresh MuJoCo and Atari
policies."""

from __future__ import annotations

import json
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from minions import evaluation
from minions.cli import main
from minions.config import WorkloadConfig
from minions.errors import RecoveryError, RunDirectoryError, WorkloadError
from minions.evaluation import EvalResult, evaluate
from minions.inference import Policy, load_policy
from minions.workload.envs import describe, make_env
from minions.workload.policy import ActorCritic
from minions.workload.state import weights_to_arrays

SHORT_HOPPER = "MinionsTestShortHopper-v5"
"""Hopper-v5 cut to 8 steps an episode: MuJoCo renders in software here (~70 ms a frame)."""
SHORT_PONG = "MinionsTestShortPong-v5"


def fresh_policy(env_id: str, **workload: Any) -> Policy:
    w = WorkloadConfig(env_id=env_id, **workload)
    space = describe(env_id)
    torch.manual_seed(0)
    return Policy.from_weights(w, space, weights_to_arrays(
        ActorCritic(space, w.hidden_sizes, w.normalize_obs)))


@pytest.fixture
def run_copy(trained_run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(trained_run, tmp_path / "cp"))


@pytest.fixture
def short_hopper() -> Iterator[str]:
    gym.register(SHORT_HOPPER, entry_point="gymnasium.envs.mujoco.hopper_v5:HopperEnv",
                 max_episode_steps=8)
    yield SHORT_HOPPER
    del gym.registry[SHORT_HOPPER]


@pytest.fixture
def short_pong() -> Iterator[str]:
    """ALE/Pong-v5 cut to 600 frames (150 preprocessed steps)."""
    import ale_py

    gym.register_envs(ale_py)
    spec = gym.spec("ALE/Pong-v5")
    gym.register(SHORT_PONG, entry_point=spec.entry_point, kwargs=spec.kwargs,
                 max_episode_steps=600)
    yield SHORT_PONG
    del gym.registry[SHORT_PONG]


@pytest.fixture
def own_mujoco_gl(monkeypatch: pytest.MonkeyPatch) -> None:
    """Whatever MUJOCO_GL evaluate sets is undone after the test."""
    if "MUJOCO_GL" not in os.environ:
        monkeypatch.delenv("MUJOCO_GL", raising=False)
    else:
        monkeypatch.setenv("MUJOCO_GL", os.environ["MUJOCO_GL"])


def read_video(path: str) -> list[np.ndarray]:
    """The frames of an mp4, decoded by imageio-ffmpeg's ffmpeg."""
    import imageio.v3 as iio

    return list(iio.imiter(path, plugin="FFMPEG"))


# ---------------------------------------------------------------------------- policy


def test_load_policy_acts_on_one_observation_or_a_batch(trained_run: Path) -> None:
    policy = load_policy(trained_run)
    assert policy.env_id == "CartPole-v1" and policy.space.discrete
    assert not policy.model.training
    env = make_env(policy.env_id)
    obs = np.stack([env.reset(seed=s)[0] for s in range(8)])
    batch = policy.act(obs)
    assert batch.shape == (8,) and batch.dtype == np.int64
    assert [int(policy.act(o)) for o in obs] == batch.tolist()
    assert np.array_equal(batch, policy.params(obs).argmax(-1))
    # stochastic: seeded calls repeat, and they are samples (not always the argmax)
    many = np.repeat(obs[:1], 500, axis=0)
    a, b = policy.act(many, deterministic=False, seed=3), policy.act(many, False, seed=3)
    assert np.array_equal(a, b) and 0 < a.mean() < 1
    with pytest.raises(ValueError, match=r"shaped \(4,\)"):
        policy.act(np.zeros(5, np.float32))


def test_the_policy_normalises_observations_with_its_statistics() -> None:
    policy = fresh_policy("CartPole-v1", normalize_obs=True, hidden_sizes=(16,))
    weights = weights_to_arrays(policy.model)
    weights["obs_mean"] = np.array([0.5, -1.0, 0.1, 2.0], np.float32)
    weights["obs_var"] = np.array([4.0, 0.25, 1.0, 9.0], np.float32)
    weights["actor.2.weight"] *= 100  # clear margins between the two logits
    policy = Policy.from_weights(policy.workload, policy.space, weights)
    obs = np.random.default_rng(0).normal(0, 3, (256, 4)).astype(np.float32)
    scaled = np.clip((obs - weights["obs_mean"]) / np.sqrt(weights["obs_var"] + 1e-8), -10, 10)
    with torch.no_grad():
        expected = policy.model.actor(torch.from_numpy(scaled.astype(np.float32))).numpy()
        raw = policy.model.actor(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(policy.params(obs), expected, rtol=1e-5, atol=1e-6)
    assert np.array_equal(policy.act(obs), expected.argmax(-1))
    assert not np.array_equal(policy.act(obs), raw.argmax(-1))  # the statistics matter


def test_box_actions_are_the_clipped_mean_or_a_clipped_sample() -> None:
    policy = fresh_policy("Pendulum-v1", hidden_sizes=(16,))
    weights = weights_to_arrays(policy.model)
    weights["actor.2.weight"] *= 300  # means far beyond the bounds (+-2) for some obs
    policy = Policy.from_weights(policy.workload, policy.space, weights)
    obs = np.random.default_rng(1).normal(0, 1, (64, 3)).astype(np.float32)
    means = policy.params(obs)
    actions = policy.act(obs)
    assert actions.dtype == np.float32 and actions.shape == (64, 1)
    assert (np.abs(means) > 2).any() and (np.abs(means) < 2).any()
    np.testing.assert_array_equal(actions, np.clip(means, -2, 2))
    sampled = policy.act(obs, deterministic=False, seed=0)
    assert (np.abs(sampled) <= 2).all() and not np.array_equal(sampled, actions)


def test_policy_from_weights_leaves_the_callers_rng_alone() -> None:
    space = describe("CartPole-v1")
    weights = weights_to_arrays(ActorCritic(space, (8,)))
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    Policy.from_weights(WorkloadConfig(hidden_sizes=(8,)), space, weights)
    assert torch.equal(torch.rand(3), expected)


# ---------------------------------------------------------------------------- evaluate


def test_evaluate_is_reproducible_and_seeds_episode_i_with_seed_plus_i(
        trained_run: Path) -> None:
    policy = load_policy(trained_run)
    first = evaluate(policy, episodes=4, seed=0)
    assert evaluate(policy, episodes=4, seed=0).returns == first.returns
    assert evaluate(policy, episodes=2, seed=2).returns == first.returns[2:]
    # CartPole pays 1 a step: the raw rewards summed are the lengths
    assert first.returns == [float(n) for n in first.lengths]
    assert first.mean == pytest.approx(np.mean(first.returns))
    assert first.std == pytest.approx(np.std(first.returns))
    assert (first.min, first.max) == (min(first.returns), max(first.returns))
    stochastic = evaluate(policy, episodes=4, seed=0, deterministic=False)
    assert evaluate(policy, episodes=4, seed=0, deterministic=False).returns \
        == stochastic.returns
    assert stochastic.returns != first.returns
    assert not stochastic.deterministic and first.deterministic
    data = json.loads(first.to_json())
    assert data["returns"] == first.returns and data["mean_length"] == first.mean_length


def test_evaluate_refuses_an_env_that_does_not_fit(trained_run: Path) -> None:
    with pytest.raises(WorkloadError, match="does not fit the policy of 'CartPole-v1'"):
        evaluate(load_policy(trained_run), episodes=1, env_id="Acrobot-v1")


def test_a_mujoco_video_is_a_real_mp4(short_hopper: str, own_mujoco_gl: None,
                                      tmp_path: Path) -> None:
    policy = fresh_policy("Hopper-v5")
    result = evaluate(policy, episodes=2, seed=0, video_dir=tmp_path / "videos",
                      env_id=short_hopper, progress=True)
    assert result.lengths == [8, 8] and result.env_id == short_hopper
    assert result.videos == [str(tmp_path / "videos" / f"eval-episode-{i}.mp4")
                             for i in range(2)]
    frames = read_video(result.videos[0])
    assert len(frames) >= 8 and frames[0].shape == (480, 480, 3)
    assert frames[0].std() > 1  # a picture, not a blank frame
    assert result.returns == evaluate(policy, episodes=2, env_id=short_hopper).returns


def test_an_atari_video_shows_the_raw_screen(short_pong: str, tmp_path: Path) -> None:
    policy = fresh_policy("ALE/Pong-v5")
    assert policy.space.obs_shape == (4, 84, 84)  # what the policy sees
    result = evaluate(policy, episodes=1, seed=0, video_dir=tmp_path / "v", env_id=short_pong)
    assert 120 < result.lengths[0] <= 150  # 600 frames: up to 30 no-ops, then 4 a step
    assert result.returns[0] <= -1  # the opponent scored: the game's own rewards
    frames = read_video(result.videos[0])
    assert frames[0].shape == (210, 160, 3)  # what the video shows
    assert len(frames) >= result.lengths[0]


def test_no_opengl_platform_gives_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(evaluation, "_probe_mujoco", lambda platform: f"no lib{platform}")
    with pytest.raises(WorkloadError) as info:
        evaluation.ensure_mujoco_rendering("Hopper-v5")
    message = str(info.value)
    assert "egl: no libegl; osmesa: no libosmesa" in message
    assert "MUJOCO_GL=egl" in message and "libosmesa6" in message and "--video" in message
    assert "MUJOCO_GL" not in os.environ
    monkeypatch.setenv("MUJOCO_GL", "glfw")  # the user's choice is kept
    assert evaluation.ensure_mujoco_rendering("Hopper-v5") == "glfw"


# ---------------------------------------------------------------------------- errors


def test_load_policy_says_what_is_wrong_with_a_folder(run_copy: Path, tmp_path: Path) -> None:
    with pytest.raises(RunDirectoryError, match="is not a folder"):
        load_policy(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirectoryError, match=r"not a run folder: it has no config\.json"):
        load_policy(tmp_path / "empty")
    checkpoint = run_copy / "checkpoint.pt"
    data = torch.load(checkpoint, weights_only=True)
    del data["weights"]["actor.0.weight"]
    torch.save(data, checkpoint)
    with pytest.raises(RecoveryError, match=r"checkpoint.pt does not fit the policy .*1 missing"):
        load_policy(run_copy)
    checkpoint.write_bytes(b"not a checkpoint")
    with pytest.raises(RecoveryError, match=r"checkpoint\.pt cannot be read"):
        load_policy(run_copy)
    checkpoint.unlink()
    with pytest.raises(RecoveryError, match=r"checkpoint.pt does not exist.*--resume"):
        load_policy(run_copy)


def test_a_checkpoint_from_before_a_new_workload_field_loads_as_it_resumes(
        run_copy: Path) -> None:
    """Written before `anneal_lr` existed: --resume takes it, and so must load_policy."""
    checkpoint = run_copy / "checkpoint.pt"
    data = torch.load(checkpoint, weights_only=True)
    workload = json.loads(data["workload"])
    del workload["anneal_lr"]
    data["workload"] = json.dumps(workload, sort_keys=True)
    torch.save(data, checkpoint)
    assert load_policy(run_copy).env_id == "CartPole-v1"
    workload["learning_rate"] = 1.0  # another workload is still refused
    data["workload"] = json.dumps(workload, sort_keys=True)
    torch.save(data, checkpoint)
    with pytest.raises(RecoveryError, match="another workload"):
        load_policy(run_copy)


# ---------------------------------------------------------------------------- CLI


def test_minions_eval_prints_the_numbers_and_writes_eval_json(run_copy: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(main, ["eval", str(run_copy), "--episodes", "3", "--seed", "4"])
    assert result.exit_code == 0, result.output
    data = json.loads((run_copy / "eval.json").read_text())
    expected = evaluate(load_policy(run_copy), episodes=3, seed=4)
    assert data["returns"] == expected.returns and data["lengths"] == expected.lengths
    assert {k: data[k] for k in ("env_id", "episodes", "deterministic", "seed")} == \
        {"env_id": "CartPole-v1", "episodes": 3, "deterministic": True, "seed": 4}
    assert data["mean"] == pytest.approx(expected.mean)
    assert stat.S_IMODE((run_copy / "eval.json").stat().st_mode) == 0o600
    lines = result.stdout.splitlines()
    assert "3 episodes, deterministic, seeds 4..6" in lines[0]
    assert lines[1:6] == [f"  {'mean return':12s} {expected.mean:>10.2f}",
                          f"  {'std':12s} {expected.std:>10.2f}",
                          f"  {'min':12s} {expected.min:>10.2f}",
                          f"  {'max':12s} {expected.max:>10.2f}",
                          f"  {'mean length':12s} {expected.mean_length:>10.1f}"]
    out = result.stdout
    assert f"wrote {run_copy / 'eval.json'}" in out

    stochastic = runner.invoke(main, ["eval", str(run_copy), "--episodes", "3", "--seed", "4",
                                      "--stochastic", "--no-progress"])
    assert stochastic.exit_code == 0, stochastic.output
    data = json.loads((run_copy / "eval.json").read_text())
    assert data["deterministic"] is False and data["returns"] != expected.returns


def test_minions_eval_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["eval", str(tmp_path), "--no-progress"])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {tmp_path} is not a run folder")
    result = CliRunner().invoke(main, ["eval", str(tmp_path), "--episodes", "0"])
    assert result.exit_code == 2 and "--episodes" in result.stderr


def test_eval_result_json_round_trip() -> None:
    result = EvalResult("X-v0", [1.0, 3.0], [10, 30], deterministic=True, seed=7)
    data = json.loads(result.to_json())
    assert data == {"env_id": "X-v0", "episodes": 2, "deterministic": True, "seed": 7,
                    "mean": 2.0, "std": 1.0, "min": 1.0, "max": 3.0, "mean_length": 20.0,
                    "returns": [1.0, 3.0], "lengths": [10, 30], "seconds": 0.0, "videos": []}
