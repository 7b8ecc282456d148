"""Does the simulator predict real runs? Record local runs, then predict held-out ones.

  record    real `minions deploy --backend local --scheduler fixed --actors N` runs
            of --env to --target, for every N in --actors and every seed in --seeds,
            one after the other, into --traces (one run folder each), with the
            1-minute load average at the start and end of each (load.json beside
            them). Run it on a quiet machine: the check is only as good as its runs.
            --quiet-below 1 waits before each run until the load is under 1 (a run
            of 8 actors on 2 cores leaves it near 3, a minute to decay).
  validate  fits the simulator on some of the recorded runs and predicts the others,
            each replaying its own actor counts, 100 simulated runs per prediction:
              by seed: fit on --fit-seeds (every N), predict the other seeds;
              by N:    for each N, fit on the runs of the other counts, predict N's.
            For every N it prints the real median (over the held-out seeds) of the
            time (trainer wall time, backend start and teardown included) and the
            cost (the run's ledger), the predicted median, and the error; the goal
            is within +-25% everywhere. --readme writes the table into bench/README.md.

    .venv/bin/python bench/simulator.py record --traces runs/traces/cartpole-quiet --quiet-below 1
    .venv/bin/python bench/simulator.py validate --traces runs/traces/cartpole-quiet \\
        --out runs/bench/simulator.json --readme
    .venv/bin/python bench/simulator.py record --quick --traces /tmp/t   # smoke test
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any

from _common import fmt, machine, median, minions_command, table, wait_for_quiet, write_json
from speed import update_readme

from minions.scheduling.forecast import check_run, seed_spread
from minions.scheduling.simulator import WorkloadModel
from minions.scheduling.traces import Trace, load_traces

GOAL = 0.25


def record(args: argparse.Namespace) -> int:
    folder = Path(args.traces)
    folder.mkdir(parents=True, exist_ok=True)
    loads_path = folder / "load.json"
    loads = json.loads(loads_path.read_text()) if loads_path.exists() else {}
    for seed in args.seeds:
        for n in args.actors:  # every count once per seed: a load change hits them all
            name = f"{args.name}-a{n}-s{seed}"
            if (folder / name / "summary.json").exists():
                print(f"  {name}: recorded already, kept")
                continue
            cmd = [*minions_command(), "deploy", "--backend", "local", "--no-progress",
                   "--no-tensorboard", "--env", args.env, "--scheduler", "fixed",
                   "--actors", str(n), "--max-actors", str(max(args.actors)),
                   "--seed", str(seed), "--max-rounds", str(args.max_rounds),
                   "--runs-root", str(folder), "--run-name", name, *args.deploy_arg]
            if args.target is not None:
                cmd += ["--target", str(args.target)]
            if args.quiet_below is not None:
                wait_for_quiet(args.quiet_below, args.quiet_wait_s)
            start = os.getloadavg()[0]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode not in (0, 1):
                print(proc.stdout + proc.stderr)
                raise SystemExit(f"{name} failed (exit {proc.returncode})")
            loads[name] = {"load_1min_start": start, "load_1min_end": os.getloadavg()[0],
                           "process_wall_s": wall}
            loads_path.write_text(json.dumps(loads, indent=1) + "\n")
            print(f"  {name}: {wall:.1f} s, load {start:.2f} -> {loads[name]['load_1min_end']:.2f}",
                  flush=True)
    return 0


def actors_of(trace: Trace) -> int:
    return trace.rounds[0].actors


def seed_of(trace: Trace) -> int:
    return int(trace.run_id.rsplit("-s", 1)[1].split("-")[0])


def predict(fit_on: list[Trace], held: list[Trace], runs: int) -> list[dict[str, Any]]:
    model = WorkloadModel.fit(fit_on)
    out = []
    for trace in held:
        check = check_run(model, trace, runs, granularity_s=1.0)
        out.append({"run_id": trace.run_id, "actors": actors_of(trace),
                    "real_time_s": check.real_time_s, "real_cost": check.real_cost,
                    "real_rounds": check.real_rounds,
                    "predicted_time_s": check.predicted.time_s.median,
                    "predicted_cost": check.predicted.cost.median,
                    "predicted_rounds": check.predicted.rounds.median,
                    "predicted_reached": check.predicted.reached,
                    "same_rounds_time_s": check.same_rounds.time_s.median,
                    "same_rounds_cost": check.same_rounds.cost.median})
    return out


def per_count(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    counts = sorted({r["actors"] for r in rows})
    out = []
    for n in counts:
        mine = [r for r in rows if r["actors"] == n]
        real_t, pred_t = median([r["real_time_s"] for r in mine]), median(
            [r["predicted_time_s"] for r in mine])
        real_c, pred_c = median([r["real_cost"] for r in mine]), median(
            [r["predicted_cost"] for r in mine])
        out.append({"actors": n, "runs": len(mine), "real_time_s": real_t,
                    "predicted_time_s": pred_t, "time_error": pred_t / real_t - 1,
                    "real_cost": real_c, "predicted_cost": pred_c,
                    "cost_error": pred_c / real_c - 1,
                    "real_rounds": median([r["real_rounds"] for r in mine]),
                    "predicted_rounds": median([r["predicted_rounds"] for r in mine]),
                    "same_rounds_time_error": median(
                        [r["same_rounds_time_s"] / r["real_time_s"] - 1 for r in mine]),
                    "same_rounds_cost_error": median(
                        [r["same_rounds_cost"] / r["real_cost"] - 1 for r in mine])})
    return out


def validate(args: argparse.Namespace) -> int:
    traces = load_traces(Path(args.traces), args.env)
    loads_path = Path(args.traces) / "load.json"
    recorded = {t.run_id for t in traces}   # the folder may hold other envs' runs too
    loads = {name: load for name, load in (json.loads(loads_path.read_text()) if
             loads_path.exists() else {}).items() if name in recorded}
    by_seed_rows = predict([t for t in traces if seed_of(t) in args.fit_seeds],
                           [t for t in traces if seed_of(t) not in args.fit_seeds], args.runs)
    by_count_rows: list[dict[str, Any]] = []
    for n in sorted({actors_of(t) for t in traces}):
        by_count_rows += predict([t for t in traces if actors_of(t) != n],
                                 [t for t in traces if actors_of(t) == n], args.runs)
    results = {"by seed": per_count(by_seed_rows), "by actor count": per_count(by_count_rows)}
    header = ["held out", "N", "runs", "real time s", "predicted", "error", "real cost m$",
              "predicted", "error", "rounds real / predicted",
              "time / cost error at the real rounds"]
    rows = []
    for kind, lines in results.items():
        for r in lines:
            rows.append([kind, r["actors"], r["runs"], fmt(r["real_time_s"], 1),
                         fmt(r["predicted_time_s"], 1), f"{100 * r['time_error']:+.0f}%",
                         fmt(1e3 * r["real_cost"], 3), fmt(1e3 * r["predicted_cost"], 3),
                         f"{100 * r['cost_error']:+.0f}%",
                         f"{fmt(r['real_rounds'], 0)} / {fmt(r['predicted_rounds'], 0)}",
                         f"{100 * r['same_rounds_time_error']:+.0f}% / "
                         f"{100 * r['same_rounds_cost_error']:+.0f}%"])
    worst = max(abs(r[k]) for lines in results.values() for r in lines
                for k in ("time_error", "cost_error"))
    worst_timing = max(abs(r[k]) for lines in results.values() for r in lines
                       for k in ("same_rounds_time_error", "same_rounds_cost_error"))
    load_values = [v[k] for v in loads.values() for k in ("load_1min_start", "load_1min_end")]
    verdict = "met" if worst <= GOAL else "not met"
    noise = [dataclasses.asdict(s) for s in seed_spread(traces)]
    worst_noise = max((abs(r[k]) for r in noise for k in ("worst_time_error",
                                                          "worst_cost_error")
                       if r[k] is not None), default=None)
    title = (f"{args.env}: simulator against held-out real local runs (fit seeds "
             f"{','.join(map(str, args.fit_seeds))}; {len(traces)} runs; worst error "
             f"{100 * worst:.0f}%, goal +-{100 * GOAL:.0f}%: {verdict}; at the real round "
             f"counts {100 * worst_timing:.0f}%"
             + ("" if worst_noise is None else
                f"; the other seeds' median at the same N misses by up to "
                f"{100 * worst_noise:.0f}%") + ")")
    noise_header = ["N", "runs", "rounds to the target", "worst time error", "worst cost error"]
    noise_rows = [[r["actors"], len(r["rounds"]), ", ".join(map(str, r["rounds"])),
                   f"{100 * r['worst_time_error']:+.0f}%",
                   "-" if r["worst_cost_error"] is None else f"{100 * r['worst_cost_error']:+.0f}%"]
                  for r in noise]
    noise_title = ("Seed noise: each run predicted by the median of the other seeds' real "
                   "runs at its N")
    print(table(title, header, rows))
    if noise_rows:
        print(table(noise_title, noise_header, noise_rows))
    if load_values:
        print(f"load average (1 min) at the runs' starts and ends: {min(load_values):.2f} to "
              f"{max(load_values):.2f}")
    write_json(args.out, {"bench": "simulator", "machine": machine(), "results": results,
                          "rows": {"by seed": by_seed_rows, "by actor count": by_count_rows},
                          "loads": loads, "worst_error": worst, "seed_noise": noise,
                          "worst_seed_noise": worst_noise,
                          "worst_error_at_real_rounds": worst_timing})
    if args.readme:
        md = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        md += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
        if noise_rows:
            md += ["", f"*{noise_title}:*", "", "| " + " | ".join(noise_header) + " |",
                   "|" + "---|" * len(noise_header)]
            md += ["| " + " | ".join(str(c) for c in r) + " |" for r in noise_rows]
        if load_values:
            md += ["", f"1-minute load average at the recorded runs' starts and ends: "
                       f"{min(load_values):.2f} to {max(load_values):.2f}."]
        update_readme(f"simulator-{args.env}", "\n".join(md))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record real local runs")
    rec.add_argument("--quick", action="store_true",
                     help="smoke test: N 1 and 2, seed 0, 2 rounds, no target")
    val = sub.add_parser("validate", help="predict held-out runs")
    for p in (rec, val):
        p.add_argument("--traces", required=True, help="folder of the recorded run folders")
        p.add_argument("--env", default="CartPole-v1")
    rec.add_argument("--actors", default="1,2,4,8", help="actor counts N, comma-separated")
    rec.add_argument("--seeds", default="0,1,2,3,4", help="seeds, comma-separated")
    rec.add_argument("--target", type=float, default=475.0)
    rec.add_argument("--max-rounds", type=int, default=60)
    rec.add_argument("--quiet-below", type=float, default=None, metavar="LOAD",
                     help="before each run, wait until the 1-minute load average is under LOAD")
    rec.add_argument("--quiet-wait-s", type=float, default=180.0,
                     help="the longest --quiet-below waits before a run (it starts anyway)")
    rec.add_argument("--name", default="cartpole")
    rec.add_argument("--deploy-arg", action="append", default=[],
                     help="extra argument for `minions deploy` (repeatable)")
    val.add_argument("--fit-seeds", default="0,1", help="seeds the by-seed fit uses")
    val.add_argument("--runs", type=int, default=100, help="simulated runs per prediction")
    val.add_argument("--out", default=None, help="write the results as JSON here")
    val.add_argument("--readme", action="store_true",
                     help="write the table into bench/README.md between its markers")
    args = parser.parse_args(argv)
    if args.command == "record":
        args.actors = [int(x) for x in args.actors.split(",")]
        args.seeds = [int(x) for x in args.seeds.split(",")]
        if args.quick:
            args.actors, args.seeds, args.max_rounds, args.target = [1, 2], [0], 2, None
        return record(args)
    args.fit_seeds = [int(x) for x in args.fit_seeds.split(",")]
    return validate(args)


if __name__ == "__main__":
    raise SystemExit(main())
