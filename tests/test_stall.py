"""A client with no token must not stall a run (the outside review's finding 1).

Before the fix, 16 calls that sent headers and never a body, held open on
each instance, made every call of a 3-round CartPole run fail with
RESOURCE_EXHAUSTED. bench/stall.py measures the same thing over seeds.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from minions.testing.attack import BodilessFlood, local_run_targets
from minions.testing.kill_resume import deploy

RUN = ("--env", "CartPole-v1", "--actors", "4", "--max-rounds", "3", "--target", "1e9",
       "--seed", "0")


def timed_deploy(runs_root: Path, name: str) -> float:
    start = time.monotonic()
    result = deploy(runs_root, "--run-name", name, *RUN, timeout=300)
    wall = time.monotonic() - start
    # a run that stops at its round limit short of the target exits 1
    assert result.returncode == 1, result.stderr[-3000:]
    summary = json.loads((runs_root / name / "summary.json").read_text())
    assert summary["rounds"] == 3 and summary["stop_reason"] == "round limit", summary
    return wall


@pytest.mark.slow
def test_a_run_finishes_while_a_no_token_client_holds_bodiless_calls(tmp_path: Path) -> None:
    runs_root = tmp_path / "runs"
    quiet = timed_deploy(runs_root, "quiet")
    with BodilessFlood(local_run_targets(runs_root / "attacked"), calls_per_instance=16,
                       limit_s=300) as flood:
        attacked = timed_deploy(runs_root, "attacked")
    instances = len(list((runs_root / "attacked" / "logs").glob("*.log")))
    assert flood.opened >= 16 * 2, (flood.opened, instances)  # it really held calls open
    refused = flood.ended.get("UNAUTHENTICATED", 0)
    # the calls held open when the run stops its instances end UNAVAILABLE (at most the
    # 16 per instance the flood keeps open); every other call must have been refused
    held_at_stop = min(flood.ended.get("UNAVAILABLE", 0), 16 * instances)
    assert refused >= 0.9 * (sum(flood.ended.values()) - held_at_stop), flood.ended
    assert attacked <= 2 * quiet + 5, f"attacked {attacked:.1f} s vs quiet {quiet:.1f} s"
