"""Ray against the local backend: instance start and round overhead, interleaved.

(a) instance start: place to Ready (health check answered) for one instance,
    local and Ray alternating, `--starts` each; the embedded Ray's own start
    (`ray.init`, once per command) is reported apart.
(b) round overhead: a real `minions deploy` of `--rounds` CartPole rounds on
    each backend, alternating, `--seeds` seeds; the median `overhead_time`
    (round time less launch, the slowest actor and the learner) and wall time.
The 1-minute load average is printed at the start and with each row.

    .venv/bin/python bench/ray_overheads.py --seeds 3 --out runs/bench/ray.json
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

from _common import REPO, busy_note, machine, median, write_json

from minions.backend import Backend, BackendContext
from minions.testing.backend_contract import contract_spec, start
from minions_local import LocalBackend
from minions_ray.backend import RayBackend

BACKENDS = ("local", "ray")


def one_start(backend: Backend) -> float:
    t0 = time.monotonic()
    [ready] = start(backend, [contract_spec(backend)], timeout_s=120)
    wall = time.monotonic() - t0
    backend.stop([ready.handle])
    return wall


def starts(root: Path, n: int) -> dict[str, Any]:
    local = LocalBackend(BackendContext(runs_root=root, run_id="bench-local"))
    ray = RayBackend(BackendContext(runs_root=root, run_id="bench-ray"))
    t0 = time.monotonic()
    ray._connect()  # the embedded Ray's start, once per command
    ray_up = time.monotonic() - t0
    times: dict[str, list[float]] = {name: [] for name in BACKENDS}
    try:
        for _ in range(n):
            times["local"].append(one_start(local))
            times["ray"].append(one_start(ray))
    finally:
        local.close()
        ray.close()
    return {"ray_start_s": ray_up, "starts_s": times}


def deploy(root: Path, backend: str, seed: int, rounds: int) -> dict[str, Any]:
    name = f"{backend}-{seed}"
    argv = [sys.executable, "-m", "minions.cli", "deploy", "--no-progress", "--runs-root",
            str(root), "--run-name", name, "--backend", backend, "--env", "CartPole-v1",
            "--max-rounds", str(rounds), "--target", "1e9", "--seed", str(seed)]
    t0 = time.monotonic()
    subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=900)
    wall = time.monotonic() - t0
    lines = (root / name / "metrics.jsonl").read_text().splitlines()
    overheads = [json.loads(line)["overhead_time"] for line in lines if line.strip()]
    return {"backend": backend, "seed": seed, "wall_s": wall, "rounds": len(overheads),
            "overhead_median_s": median(overheads), "loadavg_1": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--starts", type=int, default=5)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    note = busy_note()
    if note:
        print(note)
    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "runs"
        a = starts(root, args.starts)
        print(f"(a) embedded Ray start {a['ray_start_s']:.2f} s")
        for name in BACKENDS:
            times = a["starts_s"][name]
            print(f"    {name:5s} place->Ready median {median(times):.2f} s "
                  f"({', '.join(f'{t:.2f}' for t in times)})")
        rows = [deploy(root, backend, seed, args.rounds)
                for seed in range(args.seeds) for backend in BACKENDS]
    print(f"(b) {args.rounds}-round CartPole deploys, alternating")
    for r in rows:
        print(f"    {r['backend']:5s} seed {r['seed']}: overhead_time median "
              f"{r['overhead_median_s']:.3f} s over {r['rounds']} rounds, wall "
              f"{r['wall_s']:.1f} s, load {r['loadavg_1']:.2f}")
    for name in BACKENDS:
        mine = [r for r in rows if r["backend"] == name]
        print(f"    {name:5s} median of seeds: overhead_time "
              f"{median([r['overhead_median_s'] for r in mine]):.3f} s, wall "
              f"{median([r['wall_s'] for r in mine]):.1f} s")
    write_json(args.out, {"machine": machine(), "starts": a, "deploys": rows})


if __name__ == "__main__":
    main()
