"""A real `minions deploy` with and without a no-token client holding bodiless calls.

The outside security review stalled every run with a client that opens
calls, sends headers and never a body (16 per instance made a 3-round
CartPole run fail with RESOURCE_EXHAUSTED). This runs the same deploy
undisturbed and under that flood (minions.testing.attack.BodilessFlood),
interleaved per seed, and reports wall times, their ratio, the medians and
the load average. The goal (issue 11): attacked <= 2 x quiet + a few seconds.

    .venv/bin/python bench/stall.py --seeds 3 --out runs/bench/stall.json
    .venv/bin/python bench/stall.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import REPO, busy_note, fmt, machine, median, table, write_json

from minions.testing.attack import BodilessFlood, local_run_targets


def deploy(runs_root: Path, name: str, seed: int, rounds: int) -> tuple[float, int]:
    """(wall seconds from spawn to exit, exit code) of one real deploy."""
    argv = [sys.executable, "-m", "minions.cli", "deploy", "--no-progress", "--runs-root",
            str(runs_root), "--run-name", name, "--env", "CartPole-v1", "--actors", "4",
            "--max-rounds", str(rounds), "--target", "1e9", "--seed", str(seed)]
    start = time.monotonic()
    result = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=900)
    wall = time.monotonic() - start
    if result.returncode not in (0, 1):
        print(result.stderr[-2000:], file=sys.stderr)
    return wall, result.returncode


def rounds_done(run_dir: Path) -> int:
    try:
        return int(json.loads((run_dir / "summary.json").read_text())["rounds"])
    except (OSError, ValueError, KeyError):
        return 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=16, help="bodiless calls per instance")
    parser.add_argument("--quick", action="store_true", help="1 seed, 2 rounds")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    seeds, rounds = (1, 2) if args.quick else (args.seeds, args.rounds)
    note = busy_note()
    if note:
        print(note)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "runs"
        for seed in range(seeds):
            quiet, quiet_rc = deploy(root, f"quiet-{seed}", seed, rounds)
            name = f"attacked-{seed}"
            with BodilessFlood(local_run_targets(root / name), args.calls) as flood:
                attacked, attacked_rc = deploy(root, name, seed, rounds)
            rows.append({
                "seed": seed, "quiet_s": quiet, "attacked_s": attacked,
                "ratio": attacked / quiet, "quiet_rounds": rounds_done(root / f"quiet-{seed}"),
                "attacked_rounds": rounds_done(root / name), "exit_codes": [quiet_rc, attacked_rc],
                "calls_opened": flood.opened, "calls_ended": dict(flood.ended),
                "loadavg_1": os.getloadavg()[0],
            })
            print(f"seed {seed}: quiet {quiet:.1f} s, attacked {attacked:.1f} s, "
                  f"{flood.opened} bodiless calls opened, ended {flood.ended}", flush=True)
    body = [[r["seed"], fmt(r["quiet_s"]), fmt(r["attacked_s"]), fmt(r["ratio"]),
             f"{r['quiet_rounds']}/{r['attacked_rounds']}", r["calls_opened"],
             fmt(r["loadavg_1"])] for r in rows]
    med_q, med_a = median([r["quiet_s"] for r in rows]), median([r["attacked_s"] for r in rows])
    body.append(["median", fmt(med_q), fmt(med_a), fmt(med_a / med_q), "", "", ""])
    print(table(f"CartPole-v1, {rounds} rounds, 4 actors, {args.calls} bodiless no-token calls "
                "per instance", ["seed", "quiet s", "attacked s", "ratio", "rounds q/a",
                                 "calls opened", "load 1m"], body))
    goal = med_a <= 2 * med_q + 5
    print(f"goal attacked <= 2 x quiet + 5 s: {'met' if goal else 'NOT met'} "
          f"({med_a:.1f} s vs {2 * med_q + 5:.1f} s)")
    write_json(args.out, {"machine": machine(), "rounds": rounds, "calls": args.calls,
                          "runs": rows, "median_quiet_s": med_q, "median_attacked_s": med_a,
                          "goal_met": goal})


if __name__ == "__main__":
    main()
