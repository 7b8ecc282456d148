"""The paper's tasks, user envs and their errors, end to end on the local backend.

Every task of the paper builds and completes a short round through real
runtime subprocesses; a user env named `module:attr` trains there too
(the runtime imports it); unsupported spaces fail with an error that names
the space and what is supported.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from minions.config import PRESETS, WorkloadConfig, build, load_config
from minions.errors import WorkloadError
from minions.trainer import Trainer
from minions.workload.envs import describe, make_vector_env
from minions.workload.policy import ActorCritic
from minions.workload.rollout import sample
from minions.workload.state import load_weights

MUJOCO = ["Hopper-v5", "HalfCheetah-v5", "Humanoid-v5"]
ATARI = ["ALE/SpaceInvaders-v5", "ALE/Qbert-v5", "ALE/Gravitar-v5"]


def run(tmp_path: Path, name: str, run: dict[str, Any], workload: dict[str, Any]
        ) -> tuple[Trainer, list[dict[str, Any]]]:
    config = load_config(None, {"runs_root": str(tmp_path), "run_name": name,
                                "progress": False, "target": 1e9, **run}, workload)
    trainer = Trainer(config)
    summary = trainer.run()
    lines = (Path(summary.run_dir) / "metrics.jsonl").read_text().splitlines()
    return trainer, [json.loads(x) for x in lines]


@pytest.mark.slow
@pytest.mark.parametrize("env_id", MUJOCO)
def test_mujoco_task_completes_a_round_with_its_preset(tmp_path: Path, env_id: str) -> None:
    trainer, metrics = run(tmp_path, "m", {"max_rounds": 2, "actors": 1, "preset": "mujoco"},
                           {"env_id": env_id, "num_envs": 2, "steps_per_env": 16,
                            "epochs": 1})
    assert [m["env_steps"] for m in metrics] == [32, 32]
    assert all(np.isfinite(m["learner_loss"]) for m in metrics)
    # the preset's normalisation is on: statistics of both rounds' observations
    # are in the checkpoint and in the weights the next round's functions get
    checkpoint = torch.load(tmp_path / "m" / "checkpoint.pt", weights_only=True)
    assert checkpoint["obs_rms"]["count"] == pytest.approx(64, abs=1e-3)
    weights = {k: v.numpy() for k, v in checkpoint["weights"].items()}
    np.testing.assert_allclose(weights["obs_mean"], trainer.obs_rms.mean, rtol=1e-5)
    np.testing.assert_allclose(weights["obs_var"], trainer.obs_rms.var, rtol=1e-5)
    assert weights["ret_var"][0] == pytest.approx(trainer.ret_rms.var, rel=1e-5)
    # the preset's initial log std, moved by at most 2 tiny updates
    np.testing.assert_allclose(weights["log_std"], PRESETS["mujoco"]["log_std_init"], atol=0.05)
    restored = ActorCritic(describe(env_id), (256, 256), normalize_obs=True)
    load_weights(restored, weights)
    assert torch.equal(restored.obs_var, torch.from_numpy(weights["obs_var"]))


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ATARI)
def test_atari_task_completes_a_round_with_frames_as_uint8(tmp_path: Path, env_id: str
                                                            ) -> None:
    _, metrics = run(tmp_path, "a", {"max_rounds": 1, "actors": 1, "preset": "atari"},
                     {"env_id": env_id, "num_envs": 2, "steps_per_env": 8, "epochs": 1,
                      "minibatch_size": 16})
    assert metrics[0]["env_steps"] == 16
    assert np.isfinite(metrics[0]["learner_loss"])
    # the learner got the weights (first round: no optimizer state yet) and 16
    # stacked frames of 4 x 84 x 84 bytes, compressed to less than half
    # (the preset's one shared trunk: the paper's two CNNs would be twice the bytes)
    weights = sum(p.numel() * 4 for p in ActorCritic(describe(env_id), (256,),
                                                     shared_trunk=True).state_dict().values())
    frames = 16 * 4 * 84 * 84
    assert weights < metrics[0]["bytes_to_learner"] < weights + frames / 2


def test_atari_preprocessing_and_the_papers_cnn() -> None:
    space = describe("ALE/SpaceInvaders-v5")
    assert space.image and space.discrete and space.obs_shape == (4, 84, 84)
    model = ActorCritic(space, (256, 256))
    convs = [m for m in model.actor if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(8, 8), (4, 4), (11, 11)]
    assert [c.stride for c in convs] == [(4, 4), (2, 2), (1, 1)]
    assert [type(m) for m in model.critic] == [type(m) for m in model.actor]
    envs = make_vector_env("ALE/SpaceInvaders-v5", 2)
    rollout = sample(model, envs, 6, 0.99, seed=1)
    envs.close()
    assert rollout.arrays["obs"].dtype == np.uint8
    assert rollout.arrays["obs"].shape == (6, 2, 4, 84, 84)
    assert rollout.arrays["obs"].max() > 0


def test_a_shared_trunk_is_one_cnn_under_a_policy_and_a_value_head() -> None:
    space = describe("ALE/SpaceInvaders-v5")
    torch.manual_seed(0)
    model = ActorCritic(space, (), shared_trunk=True)
    convs = [m for m in model.trunk if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(8, 8), (4, 4), (11, 11)]
    assert isinstance(model.actor, torch.nn.Linear) and model.actor.out_features == 6
    assert isinstance(model.critic, torch.nn.Linear) and model.critic.out_features == 1
    two = ActorCritic(space, ())
    trunk = sum(p.numel() for p in model.trunk.parameters())
    assert sum(p.numel() for p in model.parameters()) == \
        sum(p.numel() for p in two.parameters()) - trunk
    # both heads read the same features, and both losses train the trunk
    frames = torch.randint(0, 256, (8, 4, 84, 84), dtype=torch.uint8)
    features = model.trunk(frames)
    torch.testing.assert_close(model.dist_params(frames), model.actor(features))
    torch.testing.assert_close(model.value(frames), model.critic(features).squeeze(-1))
    for loss in (model.value(frames).sum(), model.dist_params(frames)[:, 0].sum()):
        model.zero_grad()
        loss.backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0
                   for p in model.trunk.parameters())


def test_the_atari_preset_shares_the_trunk_and_the_paper_preset_does_not() -> None:
    space = describe("ALE/Qbert-v5")
    for preset, shared in (("atari", True), ("paper", False)):
        cfg = load_config(None, {"preset": preset}, {"env_id": "ALE/Qbert-v5"}).workload
        model = ActorCritic.for_workload(space, cfg)
        assert cfg.shared_trunk is shared
        assert isinstance(model.trunk, torch.nn.Identity) is not shared


def test_a_shared_trunk_is_refused_for_vector_observations() -> None:
    with pytest.raises(WorkloadError, match=r"shared_trunk is for image.*shared_trunk = false"):
        ActorCritic(describe("CartPole-v1"), (64, 64), shared_trunk=True)


def test_image_policy_refuses_obs_normalisation() -> None:
    with pytest.raises(WorkloadError, match="normalize_obs"):
        ActorCritic(describe("ALE/Qbert-v5"), (256, 256), normalize_obs=True)


def test_presets_are_valid_workloads() -> None:
    for name, values in PRESETS.items():
        build(WorkloadConfig, dict(values), f"preset {name}")


@pytest.mark.slow
def test_user_env_by_module_and_class_trains_in_the_runtime(tmp_path: Path) -> None:
    trainer, metrics = run(tmp_path, "u", {"max_rounds": 10, "actors": 2, "target": 7.5},
                           {"env_id": "tests.user_envs:MatchSign", "num_envs": 4,
                            "steps_per_env": 128, "hidden_sizes": [16], "epochs": 8,
                            "minibatch_size": 128})
    rewards = [m["reward_mean"] for m in metrics]
    assert 2.5 < rewards[0] < 5.5  # random play earns 4 of 8
    assert trainer.summary.target_reached, rewards


@pytest.mark.parametrize("env_id", ["tests.user_envs:MatchSign",
                                    "tests.user_envs:MinionsUser/MatchSign-v0"])
def test_user_env_by_class_or_registered_id(env_id: str) -> None:
    space = describe(env_id)
    assert space.obs_shape == (1,) and space.discrete and space.action_dim == 2


@pytest.mark.parametrize(("env_id", "naming"), [
    ("tests.user_envs:DictObservations", r"observation space Dict.*supported are a flat Box"),
    ("tests.user_envs:MultiBinaryActions", r"action space MultiBinary.*supported are Discrete"),
    ("tests.user_envs:NOT_AN_ENV", r"is a int, not a gymnasium.Env subclass"),
    ("tests.user_envs:make_match_sign", r"declared as an env factory.*minions.envs:NAME"),
    ("tests.user_envs:NoSuchThing", r"has no attribute 'NoSuchThing'"),
    ("tests.no_such_module:Env", r"cannot be imported.*installed packages"),
])
def test_user_env_errors_name_the_problem(env_id: str, naming: str) -> None:
    with pytest.raises(WorkloadError, match=naming) as info:
        describe(env_id)
    assert env_id in str(info.value)


def test_a_bad_user_env_fails_the_run_before_any_function_starts(tmp_path: Path) -> None:
    config = load_config(None, {"runs_root": str(tmp_path), "progress": False},
                         {"env_id": "tests.user_envs:DictObservations"})
    with pytest.raises(WorkloadError, match="observation space Dict"):
        Trainer(config)
    assert not any(tmp_path.iterdir())


def test_sampling_clips_actions_to_the_box_and_keeps_the_raw_ones() -> None:
    space = describe("Hopper-v5")
    model = ActorCritic(space, (8,), log_std_init=1.0)  # std e: most samples leave [-1, 1]
    envs = make_vector_env("Hopper-v5", 2)
    seen: list[np.ndarray] = []
    step = envs.step

    def record(action: np.ndarray) -> Any:
        seen.append(action.copy())
        return step(action)

    envs.step = record  # type: ignore[method-assign]
    rollout = sample(model, envs, 20, 0.99, 0, space.action_low, space.action_high)
    envs.close()
    assert np.abs(rollout.arrays["actions"]).max() > 1.0  # PPO needs the unclipped sample
    assert max(np.abs(a).max() for a in seen) <= 1.0


@pytest.mark.slow
def test_episodes_go_on_across_rounds_through_the_runtime(tmp_path: Path) -> None:
    """CartPole in rounds of 8 steps per env: with the episodes restarting every round no
    return can pass 8; carried, whole random episodes (about 22 steps) end in later
    rounds, and the checkpoint holds the states the next round would go on from."""
    run_args = {"max_rounds": 5, "actors": 2}
    workload = {"env_id": "CartPole-v1", "num_envs": 2, "steps_per_env": 8, "epochs": 1}
    _, restarted = run(tmp_path, "restart", run_args, workload)
    assert max(m["reward_mean"] or 0.0 for m in restarted) <= 8.0
    _, carried = run(tmp_path, "carry", run_args, {**workload, "continue_episodes": True})
    assert max(m["reward_mean"] or 0.0 for m in carried) > 8.0
    checkpoint = torch.load(tmp_path / "carry" / "checkpoint.pt", weights_only=True)
    assert [sorted(s) for s in checkpoint["env_states"]] == [
        ["0/classic.state", "0/length", "0/obs", "0/return", "0/time_limit.elapsed",
         "1/classic.state", "1/length", "1/obs", "1/return", "1/time_limit.elapsed"]] * 2


def test_an_env_that_cannot_be_carried_is_named_and_restarts(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING", logger="minions.trainer"):
        _, metrics = run(tmp_path, "u", {"max_rounds": 1, "actors": 1},
                               {"env_id": "tests.user_envs:MatchSign", "num_envs": 2,
                                "steps_per_env": 8, "epochs": 1, "continue_episodes": True})
    assert "tests.user_envs:MatchSign's layer MatchSign cannot be carried" in caplog.text
    assert metrics[0]["env_steps"] == 16
    assert torch.load(tmp_path / "u" / "checkpoint.pt", weights_only=True)["env_states"] == []
