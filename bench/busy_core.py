"""A busy core beside a run: CartPole-v1 to 475, quiet and with one core spinning.

For each seed, one after the other: the default `minions deploy --backend
local --target 475 --seed S` on a quiet machine, then the same command
while another process spins on one core (`python -c "while True: pass"`,
started 0.5 s before and killed after). Wall time is the deploy
subprocess's, from spawn to exit. Reported per seed and as medians: wall
time, rounds, env steps, the learner's mean update time (`learn_time` in
metrics.jsonl), and busy / quiet. The 1-minute load average is printed
before each run (the spinner adds 1 to it).

The goal (issue 15): busy / quiet <= 1.7. Before the learner fitted its
torch threads to the free cores (minions/runtime/cpus.py), the issue
measured 10.7x: a 2-thread update stalled at every barrier behind the
spinner.

    .venv/bin/python bench/busy_core.py --seeds 3 --out runs/bench/busy_core.json
    .venv/bin/python bench/busy_core.py --quick     # 1 seed, target 100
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

from _common import VENV_BIN, busy_note, fmt, machine, median, table, write_json

SPIN = [sys.executable, "-c", "while True: pass"]


def deploy(seed: int, target: float, root: Path, name: str) -> dict[str, Any]:
    exe = VENV_BIN / "minions"
    cmd = [*([str(exe)] if exe.exists() else [sys.executable, "-m", "minions.cli"]),
           "deploy", "--backend", "local", "--no-progress", "--no-tensorboard",
           "--runs-root", str(root), "--run-name", name, "--target", str(target),
           "--seed", str(seed)]
    load = os.getloadavg()[0]
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - started
    summary_path = root / name / "summary.json"
    if proc.returncode not in (0, 1) or not summary_path.exists():
        raise RuntimeError(f"{name} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    summary = json.loads(summary_path.read_text())
    rows = [json.loads(line) for line in (root / name / "metrics.jsonl").read_text().splitlines()]
    return {"wall_s": wall, "rounds": summary["rounds"], "env_steps": summary["env_steps"],
            "reached": summary["target_reached"], "load1": load,
            "learn_s": median([r["learn_time"] for r in rows]),
            "round1_s": rows[0]["round_time"] if rows else None}


def busy(seed: int, target: float, root: Path) -> dict[str, Any]:
    spinner = subprocess.Popen(SPIN)
    try:
        time.sleep(0.5)
        return deploy(seed, target, root, f"busy-{seed}")
    finally:
        spinner.kill()
        spinner.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--target", type=float, default=475.0)
    parser.add_argument("--quick", action="store_true", help="1 seed, target 100")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.target = 1, 100.0
    note = busy_note()
    if note:
        print(note)
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="minions-busy-") as tmp:
        root = Path(tmp)
        for seed in range(args.seeds):
            quiet = deploy(seed, args.target, root, f"quiet-{seed}")
            loaded = busy(seed, args.target, root)
            results.append({"seed": seed, "quiet": quiet, "busy": loaded,
                            "ratio": loaded["wall_s"] / quiet["wall_s"]})
            print(f"seed {seed}: quiet {quiet['wall_s']:.1f} s (load {quiet['load1']:.2f}), "
                  f"busy {loaded['wall_s']:.1f} s (load {loaded['load1']:.2f}), "
                  f"ratio {results[-1]['ratio']:.2f}", flush=True)
    rows = [[r["seed"], kind, fmt(r[kind]["wall_s"], 1), r[kind]["rounds"], r[kind]["env_steps"],
             fmt(r[kind]["learn_s"], 2), fmt(r[kind]["round1_s"], 2), fmt(r[kind]["load1"], 2),
             r[kind]["reached"]] for r in results for kind in ("quiet", "busy")]
    ratio = median([r["ratio"] for r in results])
    print(table("CartPole-v1 to the target, quiet vs one core spinning",
                ["seed", "machine", "wall s", "rounds", "env steps", "learn s (median)",
                 "round 1 s", "load1", "reached"], rows))
    print(f"median busy / quiet: {ratio:.2f} (goal <= 1.7: {'met' if ratio <= 1.7 else 'not met'})")
    write_json(args.out, {"machine": machine(), "target": args.target, "per_seed": results,
                          "median_ratio": ratio})
    return 0


if __name__ == "__main__":
    sys.exit(main())
