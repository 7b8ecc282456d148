"""Env ids name only what is known to make an env: nothing else is imported or called,
in the driver or in a function (workload/envs.py)."""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from minions.client import FunctionClient
from minions.config import WorkloadConfig, load_config
from minions.errors import FunctionError, WorkloadError
from minions.placement import Ready
from minions.protocol import SampleTask
from minions.runtime.settings import RuntimeSettings
from minions.serde import content_hash
from minions.testing.backend_contract import start
from minions.trainer import Trainer
from minions.workload.envs import check_env_allowed, describe, env_modules, function_settings
from minions.workload.policy import ActorCritic
from minions.workload.state import weights_to_arrays
from minions_local import LocalBackend

REPO = Path(__file__).resolve().parents[1]
MATCH_SIGN = "tests.user_envs:MatchSign"

PROBE = '''
from pathlib import Path

import gymnasium as gym

MARKER = Path(__file__).with_name("called")


def make():
    MARKER.write_text("make")
    return gym.make("CartPole-v1")


class NotAnEnv:
    def __init__(self):
        MARKER.write_text("NotAnEnv")


class Factory:
    def __call__(self):
        MARKER.write_text("instance")
        return gym.make("CartPole-v1")


INSTANCE = Factory()
'''


@pytest.fixture
def isolated_imports(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Undo what a test adds to sys.meta_path and sys.modules."""
    monkeypatch.setattr(sys, "meta_path", list(sys.meta_path))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        if name.startswith(("probe_envs", "cwd_pkg", "sibling")):
            del sys.modules[name]


@pytest.fixture
def probe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, isolated_imports: None) -> Path:
    """An importable module whose callables write a marker file when called."""
    (tmp_path / "probe_envs.py").write_text(PROBE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path / "called"


@pytest.mark.parametrize(("attr", "naming"), [
    ("make", r"'make' is a function: minions calls a function only when it is declared"),
    ("NotAnEnv", r"'NotAnEnv' is a class that is not a concrete gymnasium.Env subclass"),
    ("INSTANCE", r"'INSTANCE' is a Factory: minions calls a function only when"),
])
def test_what_is_not_known_to_make_an_env_is_refused_before_it_is_called(
        probe: Path, attr: str, naming: str) -> None:
    with pytest.raises(WorkloadError, match=naming) as info:
        describe(f"probe_envs:{attr}")
    message = str(info.value)
    assert f"'probe_envs:{attr}'" in message and "Accepted env ids" in message
    assert not probe.exists(), probe.read_text()


def test_an_undeclared_function_is_refused_with_the_fix(probe: Path) -> None:
    with pytest.raises(WorkloadError) as info:
        describe("probe_envs:make")
    assert '[project.entry-points."minions.envs"] NAME = "probe_envs:make"' in str(info.value)
    assert "gymnasium.register(" in str(info.value)
    assert not probe.exists()


@pytest.mark.timeout(30)
def test_signal_pause_is_refused_not_called() -> None:
    with pytest.raises(WorkloadError, match=r"'signal:pause' is refused.*Accepted env ids"):
        describe("signal:pause")


def test_builtins_print_is_refused_not_called(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(WorkloadError, match=r"'builtins:print' is refused"):
        describe("builtins:print")
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize("env_id", ["gymnasium.wrappers:TimeLimit", "gymnasium:Env",
                                    "..relative:Env", "os:path"])
def test_wrappers_the_base_class_and_non_modules_are_refused(env_id: str) -> None:
    with pytest.raises(WorkloadError, match="Accepted env ids"):
        describe(env_id)


def test_deploy_with_os_abort_exits_2_naming_the_accepted_forms(tmp_path: Path) -> None:
    minions = Path(sys.executable).parent / "minions"
    done = subprocess.run(
        [str(minions), "deploy", "--env", "os:abort", "--max-rounds", "1", "--no-progress",
         "--runs-root", str(tmp_path / "runs")],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert "'os:abort' is refused" in done.stderr
    assert "Accepted env ids: a registered gymnasium id" in done.stderr
    assert "minions.envs:NAME" in done.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "ALE/Pong-v5", MATCH_SIGN,
                                    "tests.user_envs:MinionsUser/MatchSign-v0"])
def test_registered_ids_and_env_classes_are_made(env_id: str) -> None:
    assert describe(env_id).discrete


def test_a_declared_factory_is_made_by_its_entry_point_name(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dist = tmp_path / "minions_test_envs-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: minions-test-envs\n"
                                   "Version: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[minions.envs]\nmatch-sign = tests.user_envs:make_match_sign\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    space = describe("minions.envs:match-sign")
    assert space.obs_shape == (1,) and space.action_dim == 2
    assert env_modules("minions.envs:match-sign") == ("tests.user_envs",)
    check_env_allowed("minions.envs:match-sign", {"tests.user_envs"})
    with pytest.raises(WorkloadError, match="may not import"):
        check_env_allowed("minions.envs:match-sign", set())
    with pytest.raises(WorkloadError, match=r"no env factory named 'other' .*match-sign"):
        describe("minions.envs:other")


def test_functions_are_told_only_the_run_env_module_and_its_folder() -> None:
    assert function_settings(MATCH_SIGN) == {"MINIONS_ENV_MODULES": "tests.user_envs",
                                             "MINIONS_ENV_PATH": str(REPO)}
    assert function_settings("CartPole-v1") == {}
    settings = RuntimeSettings.from_env({"MINIONS_TOKEN": "t" * 16,
                                         "MINIONS_ENV_MODULES": "tests.user_envs,pkg.envs",
                                         "MINIONS_ENV_PATH": f"/a:{REPO}"})
    assert settings.env_modules == ("tests.user_envs", "pkg.envs")
    assert settings.env_path == ("/a", str(REPO))
    assert RuntimeSettings.from_env({"MINIONS_TOKEN": "t" * 16}).env_modules == ()


def test_the_driver_finds_an_env_package_in_its_folder_and_only_that(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, isolated_imports: None) -> None:
    (tmp_path / "cwd_pkg").mkdir()
    (tmp_path / "cwd_pkg" / "__init__.py").write_text("")
    (tmp_path / "cwd_pkg" / "envs.py").write_text("from tests.user_envs import MatchSign\n")
    (tmp_path / "sibling.py").write_text("")
    monkeypatch.chdir(tmp_path)
    assert importlib.util.find_spec("cwd_pkg") is None  # not on sys.path
    assert describe("cwd_pkg.envs:MatchSign").action_dim == 2
    assert function_settings("cwd_pkg.envs:MatchSign")["MINIONS_ENV_PATH"] == str(tmp_path)
    assert importlib.util.find_spec("sibling") is None
    monkeypatch.chdir(REPO)
    with pytest.raises(WorkloadError, match=r"cannot be imported.*run from the folder that "
                                            r"holds sibling/ or sibling.py"):
        describe("sibling:Env")


def sample(instance: Ready, token: str, env_id: str, policy_of: str = MATCH_SIGN) -> int:
    """One real Sample call of `env_id`, with weights of a policy for `policy_of`."""
    cfg = WorkloadConfig(env_id=env_id, hidden_sizes=(8,), num_envs=2, steps_per_env=8)
    weights = weights_to_arrays(ActorCritic(describe(policy_of), cfg.hidden_sizes))
    assert instance.address
    client = FunctionClient(instance.instance_id, instance.address, token, 30.0)
    try:
        task = SampleTask(cfg, content_hash(weights), None, 1, 2, 8)
        return client.sample(task, weights).stats.env_steps
    finally:
        client.close()


def test_a_function_imports_only_the_run_env_modules_and_never_from_its_cwd(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, local_backend: LocalBackend,
        token: str) -> None:
    work = tmp_path / "work"
    work.mkdir()
    marker = tmp_path / "planted-imported"
    (work / "planted.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('imported')\n"
        "from tests.user_envs import MatchSign as Env\n")
    monkeypatch.chdir(work)  # the runtime starts here
    config = load_config(None, {"runs_root": str(tmp_path / "runs"), "progress": False},
                         {"env_id": MATCH_SIGN})
    spec = Trainer(config)._spec("actor")
    assert spec.environment["MINIONS_ENV_MODULES"] == "tests.user_envs"
    assert spec.environment["MINIONS_ENV_PATH"] == str(REPO)
    # name the planted module too: it is still not imported from the working directory
    spec = dataclasses.replace(
        spec, environment={**spec.environment, "MINIONS_ENV_MODULES": "tests.user_envs,planted"},
        secrets={"MINIONS_TOKEN": token})
    [instance] = start(local_backend, [spec])

    assert sample(instance, token, MATCH_SIGN) == 16  # loaded from MINIONS_ENV_PATH
    with pytest.raises(FunctionError, match=r"INVALID_ARGUMENT: .*'os:abort' imports module "
                                            r"'os', which this function may not import"):
        sample(instance, token, "os:abort")
    with pytest.raises(FunctionError, match=r"INVALID_ARGUMENT: .*module 'planted' cannot be "
                                            r"imported.*never from its working directory"):
        sample(instance, token, "planted:Env")
    assert not marker.exists()
    assert sample(instance, token, "CartPole-v1", "CartPole-v1") == 16  # and still serves
