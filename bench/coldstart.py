"""Local cold starts: the fork server against spawning, interleaved.

    .venv/bin/python bench/coldstart.py [--repeats 5] [--deploys 3]

Times place() -> Ready (minions.placement.wait_ready, as the core waits) for 1
and for 5 instances placed at once, on a backend whose fork server is already
up (`fork server`) and with `fork_server = false` (`spawn`), alternating the
two each repeat; then round 1 of a CartPole deploy (round_time of round 1 in
metrics.jsonl: `minions deploy --backend local --max-rounds 1`) both ways.
Prints the median of each and the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from minions.backend import BackendContext
from minions.testing.backend_contract import contract_spec, start
from minions_local import LocalBackend


def place_to_ready(backend: LocalBackend, count: int) -> float:
    began = time.perf_counter()
    ready = start(backend, [contract_spec(backend) for _ in range(count)], timeout_s=120.0)
    took = time.perf_counter() - began
    backend.stop([r.handle for r in ready])
    return took


def deploy_round_1(root: Path, fork_server: bool, seed: int) -> float:
    config = root / f"local-{fork_server}.toml"
    config.write_text(f"[backend.local]\nfork_server = {str(fork_server).lower()}\n")
    runs = root / f"runs-{fork_server}-{seed}"
    subprocess.run([sys.executable, "-m", "minions.cli", "deploy", "--backend", "local",
                    "--config", str(config), "--max-rounds", "1", "--target", "1e9",
                    "--no-progress", "--runs-root", str(runs), "--run-name", "cold",
                    "--seed", str(seed)],
                   check=False, capture_output=True, timeout=600)
    rows = [json.loads(line) for line in (runs / "cold" / "metrics.jsonl").read_text()
            .splitlines() if line.strip()]
    return float(rows[0]["round_time"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--deploys", type=int, default=3)
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()}  ({os.cpu_count()} cores)")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        forked = LocalBackend(BackendContext(runs_root=root / "runs", run_id="cold-fork"))
        spawned = LocalBackend(BackendContext(runs_root=root / "runs", run_id="cold-spawn",
                                              options={"fork_server": False}))
        began = time.perf_counter()
        place_to_ready(forked, 1)  # starts the template: not counted below
        print(f"first place of a run (template start included): "
              f"{time.perf_counter() - began:.3f} s")
        times: dict[str, list[float]] = {}
        for _ in range(args.repeats):
            for count in (1, 5):
                for name, backend in (("fork server", forked), ("spawn", spawned)):
                    times.setdefault(f"{count} instance(s), {name}", []).append(
                        place_to_ready(backend, count))
        forked.close()
        spawned.close()
        for _ in range(args.deploys):
            for fork_server in (True, False):
                name = f"round 1 of CartPole, {'fork server' if fork_server else 'spawn'}"
                times.setdefault(name, []).append(
                    deploy_round_1(root, fork_server, len(times.get(name, []))))
    print(f"{'what':45} {'median s':>9}  all")
    for name, values in times.items():
        print(f"{name:45} {statistics.median(values):9.3f}  "
              f"{' '.join(f'{v:.3f}' for v in values)}")
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
