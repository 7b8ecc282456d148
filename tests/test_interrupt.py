"""A Ctrl-C at any moment of a run's start: everything opened is closed, nothing is left
running, a summary says "interrupted", and `minions deploy` exits 130 without a traceback."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from minions.backend import Handle, LaunchSpec, Observation, PriceSheet
from minions.config import load_config
from minions.testing import kill_resume
from minions.trainer import Trainer
from minions_local import LocalBackend
from tests.conftest import interrupt_with_ctrl_c, run_instance_ids, runtime_pids

DEPLOY = [*kill_resume.DEPLOY, "--backend", "local", "--target", "1e9", "--max-rounds", "50",
          "--actors", "2", "--num-envs", "2", "--steps-per-env", "32", "--epochs", "1"]


class CtrlC(LocalBackend):
    """The local backend, with a Ctrl-C landing in one of its verbs (once, on the main
    thread: the only one a real Ctrl-C reaches). Registered as backend `ctrlc` by the
    `ctrlc_plugin` fixture, so the trainer loads it as it loads any backend."""

    name = "ctrlc"
    verb = ""
    closed = 0

    def _maybe_interrupt(self, verb: str) -> None:
        if type(self).verb == verb and threading.current_thread() is threading.main_thread():
            type(self).verb = ""
            raise KeyboardInterrupt

    def price_sheet(self) -> PriceSheet:
        self._maybe_interrupt("price_sheet")
        return super().price_sheet()

    def find(self, run_id: str | None = None) -> list[Handle]:
        self._maybe_interrupt("find")
        return super().find(run_id)

    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        started = super().place(specs)    # real processes, not yet handed to the pool
        self._maybe_interrupt("place")
        return started

    def observe(self, handles: Sequence[Handle]) -> list[Observation]:
        self._maybe_interrupt("observe")  # the core waiting for what it placed
        return super().observe(handles)

    def close(self) -> None:
        type(self).closed += 1
        super().close()


@pytest.fixture
def ctrlc_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """Register CtrlC in the `minions.backends` entry-point group, as an installed
    distribution would (a dist-info folder on sys.path); its name."""
    dist = tmp_path / "site" / "minions_ctrlc_test-0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: minions-ctrlc-test\n"
                                   "Version: 0\n")
    (dist / "entry_points.txt").write_text(
        f"[minions.backends]\n{CtrlC.name} = tests.test_interrupt:CtrlC\n")
    monkeypatch.syspath_prepend(str(dist.parent))
    return CtrlC.name


@pytest.mark.parametrize("verb", ["price_sheet", "find", "place", "observe"])
def test_an_interrupt_during_the_setup_closes_everything_and_writes_a_summary(
        tmp_path: Path, verb: str, ctrlc_plugin: str) -> None:
    runs = tmp_path / "runs"
    config = load_config(None, {"runs_root": str(runs), "run_name": verb, "max_rounds": "2",
                                "actors": "2", "progress": "false", "backend": ctrlc_plugin},
                         {"num_envs": "2", "steps_per_env": "32", "epochs": "1"})
    trainer = Trainer(config)
    assert trainer.backend_cls is CtrlC
    CtrlC.verb, CtrlC.closed = verb, 0
    with pytest.raises(KeyboardInterrupt):
        trainer.run()
    assert CtrlC.verb == ""                       # the interrupt did land in `verb`
    assert CtrlC.closed == 1
    assert trainer.summary is not None and trainer.summary.stop_reason == "interrupted"
    assert trainer.summary.rounds == 0
    written = json.loads((runs / verb / "summary.json").read_text())
    assert written["stop_reason"] == "interrupted"
    ids = run_instance_ids(runs / verb)
    assert bool(ids) == (verb in ("place", "observe"))  # the placement started runtimes ...
    assert runtime_pids(ids) == []                # ... and none is left
    assert not list((runs / verb).glob("instances/*.json"))


def first_stderr_line(proc: subprocess.Popen[str], prefix: str) -> Callable[[], bool]:
    def seen() -> bool:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        return line.startswith(prefix) or line == ""
    return seen


@pytest.mark.parametrize("moment", ["banner", "first launch", "first ledger line"])
def test_ctrl_c_early_in_a_deploy_exits_130_and_leaves_nothing(tmp_path: Path,
                                                              moment: str) -> None:
    run_dir = tmp_path / "runs" / "early"
    proc = subprocess.Popen([*DEPLOY, "--runs-root", str(tmp_path / "runs"), "--run-name",
                             "early"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=tmp_path)
    ready: Callable[[], bool] = {
        "banner": first_stderr_line(proc, "run early:"),   # the driver is about to run
        "first launch": lambda: bool(list(run_dir.glob("logs/*.log"))),
        "first ledger line": (run_dir / "ledger-open.jsonl").exists,
    }[moment]
    deadline = time.monotonic() + 120
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before the interrupt"
    err = interrupt_with_ctrl_c(proc)
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted" in err
    assert "Traceback" not in err and "AttributeError" not in err, err[-3000:]
    assert runtime_pids(run_instance_ids(run_dir)) == []
    assert not list(run_dir.glob("instances/*.json"))


@pytest.mark.slow
def test_a_sigterm_mid_round_cancels_the_actors_calls_instead_of_waiting_them_out(
        tmp_path: Path) -> None:
    """Each actor samples 1M CartPole steps (more than a minute here); a SIGTERM once
    they are at it ends the run long before that: the calls in flight are cancelled,
    not waited for, and nothing is left running."""
    run_dir = tmp_path / "runs" / "long"
    proc = subprocess.Popen([*DEPLOY, "--runs-root", str(tmp_path / "runs"), "--run-name",
                             "long", "--actors", "2", "--num-envs", "1", "--steps-per-env",
                             "1000000", "--max-rounds", "1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    ledger = run_dir / "ledger-open.jsonl"
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not (
            ledger.exists() and len(ledger.read_text().splitlines()) >= 2):
        time.sleep(0.05)
    time.sleep(5)  # the actors are ready and sampling
    assert proc.poll() is None, "the run ended before the signal"
    signalled = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    took = time.monotonic() - signalled
    assert proc.returncode == 130, err[-3000:]
    assert took < 30, f"the driver took {took:.0f} s to stop: it waited for the round"
    assert runtime_pids(run_instance_ids(run_dir)) == []
