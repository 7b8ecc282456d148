"""`minions scheduler train`'s output folder: a new one per training, never a model overwritten
without --force."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from minions.scheduling.cli import default_out_dir, scheduler

# one short sim episode, no evaluation: a few seconds
QUICK = ["--episodes", "1", "--eval-episodes", "0", "--max-actors", "2", "--max-rounds", "3"]


def train(*args: str) -> Result:
    return CliRunner().invoke(scheduler, ["train", *QUICK, *args])


def test_the_default_folder_is_new_per_source_and_per_training(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root, now = tmp_path / "schedulers", 1_800_000_000.0
    sim = default_out_dir("sim", "CartPole-v1", root, now)
    real = default_out_dir("real", "CartPole-v1", root, now)
    assert sim != real and sim.name.startswith("sim-CartPole-v1-") and sim.is_dir()
    assert real.name.startswith("real-CartPole-v1-")
    assert default_out_dir("sim", "CartPole-v1", root, now) == sim.with_name(sim.name + "-2")
    assert default_out_dir("sim", "ALE/Pong-v5", root, now).parent == root   # no subfolder

    monkeypatch.chdir(tmp_path)
    first, second = train(), train()
    assert first.exit_code == 0 and second.exit_code == 0, first.output + second.output
    folders = sorted((tmp_path / "runs" / "schedulers").iterdir())
    assert len(folders) == 2 and all(f.name.startswith("sim-CartPole-v1-") for f in folders)
    assert all((f / "best.pt").is_file() for f in folders)


def test_a_folder_with_a_model_is_refused_unless_force(tmp_path: Path) -> None:
    out = tmp_path / "cp"
    assert train("--out", str(out)).exit_code == 0
    best = (out / "best.pt").read_bytes()

    again = train("--out", str(out), "--seed", "1")
    assert again.exit_code == 2
    assert str(out) in again.output and "already holds a trained model" in again.output
    assert "--force" in again.output and "--out" in again.output
    assert (out / "best.pt").read_bytes() == best

    forced = train("--out", str(out), "--seed", "1", "--force")
    assert forced.exit_code == 0, forced.output
    assert (out / "best.pt").read_bytes() != best


def test_real_training_is_refused_before_any_run_starts(tmp_path: Path) -> None:
    out = tmp_path / "sim-model"
    out.mkdir()
    (out / "best.pt").write_bytes(b"a model")
    runs = tmp_path / "runs"
    refused = train("--episodes-from", "real", "--out", str(out), "--runs-root", str(runs))
    assert refused.exit_code == 2 and "already holds a trained model" in refused.output
    assert (out / "best.pt").read_bytes() == b"a model" and not runs.exists()


def test_out_may_be_an_empty_folder_but_not_a_file(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert train("--out", str(tmp_path / "empty")).exit_code == 0
    (tmp_path / "file").write_text("")
    refused = train("--out", str(tmp_path / "file"))
    assert refused.exit_code == 2 and "is a file" in refused.output
