"""minions.export and `minions export`: the TorchScript and ONNX files act as
`load_policy(...).act` does on real env observations (Discrete CartPole, a Box
Pendulum run trained with normalize_obs, an Atari CNN), and bad inputs are refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch
from click.testing import CliRunner

from minions.cli import main
from minions.config import WorkloadConfig
from minions.export import (
    ExportError,
    ExportMismatchError,
    check_onnx,
    env_observations,
    export,
)
from minions.inference import Policy, load_policy
from minions.workload.envs import describe
from minions.workload.policy import ActorCritic
from minions.workload.state import weights_to_arrays

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated")


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One round of Pendulum-v1 with normalised observations (real processes)."""
    from minions.config import load_config
    from minions.trainer import Trainer

    root = tmp_path_factory.mktemp("pendulum") / "runs"
    config = load_config(None, {"backend": "local", "actors": 1, "max_rounds": 1,
                                "target": 1e9, "runs_root": str(root), "run_name": "pend",
                                "progress": False},
                         {"env_id": "Pendulum-v1", "num_envs": 1, "steps_per_env": 64,
                          "epochs": 1, "normalize_obs": True})
    assert Trainer(config).run().rounds == 1
    return root / "pend"


def torchscript_actions(path: Path, obs: np.ndarray) -> np.ndarray:
    module = torch.jit.load(str(path))
    with torch.no_grad():
        return module(torch.from_numpy(obs)).numpy()


def onnx_actions(path: Path, obs: np.ndarray) -> np.ndarray:
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.asarray(session.run(["action"], {"obs": obs})[0])


def test_cli_exports_cartpole_files_that_act_as_the_policy(trained_run: Path,
                                                           tmp_path: Path) -> None:
    runner = CliRunner()
    onnx_file, ts_file = tmp_path / "cp.onnx", tmp_path / "cp.pt"
    result = runner.invoke(main, ["export", str(trained_run), "--format", "onnx", "--out",
                                  str(onnx_file)])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith(f"onnx policy written to {onnx_file} (")
    assert "input 'obs' float32(batch, 4) -> output 'action' int64(batch); checked against " \
           "PyTorch on 256 env observations" in result.stdout
    result = runner.invoke(main, ["export", str(trained_run), "--format", "TorchScript",
                                  "--out", str(ts_file), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert f"torchscript policy written to {ts_file}" in result.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cp.onnx", "cp.pt"]  # no .data, .tmp

    session = onnxruntime.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    [inp], [out] = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.shape, inp.type) == ("obs", ["batch", 4], "tensor(float)")
    assert (out.name, out.shape, out.type) == ("action", ["batch"], "tensor(int64)")

    policy = load_policy(trained_run)
    obs = env_observations(policy, 300, seed=11)
    expected = policy.act(obs)
    assert 0 < expected.mean() < 1  # both actions occur
    np.testing.assert_array_equal(onnx_actions(onnx_file, obs), expected)
    np.testing.assert_array_equal(torchscript_actions(ts_file, obs), expected)
    np.testing.assert_array_equal(onnx_actions(onnx_file, obs[:1]), expected[:1])  # any batch


def test_a_box_run_exports_normalisation_and_clipping(pendulum_run: Path, tmp_path: Path
                                                      ) -> None:
    policy = load_policy(pendulum_run)
    assert policy.model.normalize_obs
    assert policy.model.obs_mean.abs().sum() > 0  # the run's statistics are in the weights
    # spread the means beyond the bounds (+-2) so clipping happens for some observations
    obs = env_observations(policy, 200, seed=3)
    weights = weights_to_arrays(policy.model)
    weights["actor.4.weight"] *= 150
    weights["actor.4.bias"] -= np.median(
        Policy.from_weights(policy.workload, policy.space, weights).params(obs))
    wide = Policy.from_weights(policy.workload, policy.space, weights)
    means = wide.params(obs)
    assert (np.abs(means) > 2).any() and (np.abs(means) < 2).any()
    expected = wide.act(obs)
    with torch.no_grad():  # normalisation changes the actions: it is really applied
        raw = np.clip(wide.model.actor(torch.from_numpy(obs)).numpy(), -2, 2)
    assert not np.allclose(raw, expected, atol=1e-3)

    onnx_file = export(wide, "onnx", tmp_path / "wide.onnx").path
    ts_file = export(wide, "torchscript", tmp_path / "wide.pt").path
    np.testing.assert_allclose(onnx_actions(onnx_file, obs), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(torchscript_actions(ts_file, obs), expected, rtol=1e-6,
                               atol=1e-6)
    assert torchscript_actions(ts_file, obs).shape == (200, 1)

    # the ONNX check refuses a file that does not act as the policy
    weights["actor.4.bias"] += 0.5
    other = Policy.from_weights(policy.workload, policy.space, weights)
    with pytest.raises(ExportMismatchError, match=r"actions differ by up to 0\.5"):
        check_onnx(onnx_file, other, obs)


@pytest.mark.parametrize("shared, head", [(False, "actor.10.weight"), (True, "actor.weight")],
                         ids=["two-cnns", "shared-trunk"])
def test_an_atari_cnn_exports_with_uint8_frames_in(tmp_path: Path, shared: bool,
                                                   head: str) -> None:
    workload = WorkloadConfig(env_id="ALE/Pong-v5", shared_trunk=shared)
    space = describe(workload.env_id)
    torch.manual_seed(0)
    weights = weights_to_arrays(ActorCritic.for_workload(space, workload))
    weights[head] *= 100  # fresh logits are near-ties; make the argmax clear
    policy = Policy.from_weights(workload, space, weights)
    exported = export(policy, "onnx", tmp_path / "pong.onnx", check_observations=32)
    assert exported.checked_on == 32
    assert (exported.input_shape, exported.input_dtype) == (("batch", 4, 84, 84), "uint8")
    ts = export(policy, "torchscript", tmp_path / "pong.pt")
    obs = env_observations(policy, 48, seed=2)
    assert obs.dtype == np.uint8 and obs.shape == (48, 4, 84, 84)
    expected = policy.act(obs)
    np.testing.assert_array_equal(onnx_actions(exported.path, obs), expected)
    np.testing.assert_array_equal(torchscript_actions(ts.path, obs), expected)


def test_bad_exports_are_refused(trained_run: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(main, ["export", str(trained_run), "--format", "tflite"])
    assert result.exit_code == 2
    assert "'tflite' is not one of 'torchscript', 'onnx'" in result.stderr
    result = runner.invoke(main, ["export", str(tmp_path), "--format", "onnx", "--no-progress"])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {tmp_path} is not a run folder")
    result = runner.invoke(main, ["export", str(trained_run), "--format", "onnx", "--out",
                                  str(tmp_path / "missing" / "p.onnx"), "--no-progress"])
    assert result.exit_code == 2
    assert f"error: cannot write {tmp_path / 'missing' / 'p.onnx'}: folder" in result.stderr

    policy = load_policy(trained_run)
    with pytest.raises(ExportError, match="unknown export format 'tflite'; use one of "
                                          "torchscript, onnx"):
        export(policy, "tflite", tmp_path / "p")
    with pytest.raises(ExportError, match="is a folder"):
        export(policy, "torchscript", tmp_path)


def test_export_writes_into_the_run_folder_by_default(trained_run: Path, tmp_path: Path
                                                      ) -> None:
    run = Path(shutil.copytree(trained_run, tmp_path / "cp"))
    result = CliRunner().invoke(main, ["export", str(run), "--format", "torchscript",
                                       "--no-progress"])
    assert result.exit_code == 0, result.output
    assert (run / "policy.pt").is_file()
    assert "torch.jit.load(" in result.stdout
