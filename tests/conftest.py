from __future__ import annotations

import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from minions.backend import BackendContext
from minions.placement import Ready
from minions.testing.backend_contract import contract_spec, contract_token, start
from minions.workload import envs as envs_module
from minions_local import LocalBackend


def runtime_pids(instance_ids: set[str]) -> list[int]:
    """Live processes running `minions.runtime` for any of the instance ids."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().split(b"\0")
            state = (proc / "stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            continue
        if state == "Z" or b"minions.runtime" not in cmdline:
            continue
        if any(i.encode() in cmdline for i in instance_ids):
            pids.append(int(proc.name))
    return pids


def interrupt_with_ctrl_c(proc: subprocess.Popen[str], timeout: float = 60) -> str:
    """Send a deploy SIGINT and return its stderr once it exits; a deploy that does not
    exit in `timeout` is killed (not left training beside the rest of the suite)."""
    status = Path(f"/proc/{proc.pid}/status").read_text()
    masks = dict(line.split(":\t") for line in status.splitlines() if line.startswith("Sig"))
    sigint = 1 << (signal.SIGINT - 1)
    assert not int(masks["SigIgn"], 16) & sigint and not int(masks["SigBlk"], 16) & sigint, \
        "the deploy started with SIGINT ignored or blocked (inherited from the test process)"
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return err


def run_instance_ids(run_dir: Path) -> set[str]:
    return {p.stem for p in (run_dir / "logs").glob("*.log")}


@pytest.fixture
def token() -> str:
    return contract_token()


@pytest.fixture
def local_backend(tmp_path: Path, token: str) -> Iterator[LocalBackend]:
    backend = LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="test-run"))
    yield backend
    backend.stop(backend.find(None))


@pytest.fixture
def runtime(local_backend: LocalBackend) -> Iterator[Ready]:
    """One real runtime process that serves both actor and learner calls."""
    [ready] = start(local_backend, [contract_spec(local_backend, role="any")])
    yield ready
    local_backend.stop([ready.handle])


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 3-round CartPole run on the local backend (real processes), shared by
    the tests that read a run folder (report, eval, export, runs). Read it, never write:
    copy it first (`shutil.copytree`) to change anything."""
    from minions.config import load_config
    from minions.trainer import Trainer

    root = tmp_path_factory.mktemp("trained") / "runs"
    config = load_config(None, {"backend": "local", "actors": 2, "max_rounds": 3,
                                "target": 1e9, "runs_root": str(root), "run_name": "cp",
                                "progress": False}, {"env_id": "CartPole-v1"})
    summary = Trainer(config).run()
    assert summary.rounds == 3, summary
    return root / "cp"


@pytest.fixture
def in_process() -> Iterator[None]:
    """Building an ActorFunction or LearnerFunction makes this process a function's
    (limit_env_imports: no env module from the working directory); undo that after."""
    folders = getattr(envs_module, "_FOLDERS", None)
    saved = getattr(folders, "look_in_cwd", None)
    yield
    if saved is not None:
        folders.look_in_cwd = saved  # type: ignore[union-attr]
