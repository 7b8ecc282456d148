"""Reliability figures (issue 7), each from real runs on the local backend.

    python bench/reliability.py faults  [--rounds 120]   # functions killed mid-call
    python bench/reliability.py kills   [--runs 20]      # the driver killed, then resumed
    python bench/reliability.py fuzz    [--messages 10000]
    python bench/reliability.py all

faults: one run of many small rounds where actors and the learner crash
mid-call or hang (MINIONS_FAULTS); counts rounds completed, trajectories
lost or double-counted (every round must hold exactly one whole rollout per
actor), budget overruns and leftover processes.
kills: one unkilled reference run, then N runs SIGKILLed at random points
and resumed with `minions deploy --resume`; counts resumes whose final
state (round, env steps, rewards, weights, optimizer, metrics) differs from
the reference, leftover processes and budget overruns.
fuzz: raw random bytes and hostile well-formed messages to a runtime, and
calls without the run's token; counts runtime errors and refusals, and
checks the runtime still serves.
"""

from __future__ import annotations

import json
import random
import sys
import tempfile
import time
from pathlib import Path

import click
import grpc
from hypothesis import HealthCheck, given, settings

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from minions.backend import BackendContext
from minions.billing import read_ledger
from minions.testing.backend_contract import contract_spec, contract_token, start
from minions.testing.fuzzing import METHODS, learn_chunks, raw_call, sample_requests
from minions.testing.kill_resume import deploy, final_state, resume, start_and_kill
from minions_local import LocalBackend
from tests.conftest import run_instance_ids, runtime_pids
from tests.test_runtime_wire import still_serves

SMALL = ("--num-envs", "2", "--steps-per-env", "32", "--epochs", "1", "--hidden-sizes", "16",
         "--target", "1e9")


@click.group()
def main() -> None:
    """Reliability figures: faults, driver kills, fuzzing."""


@main.command()
@click.option("--rounds", default=120, show_default=True)
@click.option("--actors", default=3, show_default=True)
@click.option("--crash", default=0.08, show_default=True, help="per-call crash probability")
@click.option("--hang", default=0.02, show_default=True, help="per-call hang probability")
def faults(rounds: int, actors: int, crash: float, hang: float) -> None:
    """Actors and the learner killed mid-call in many rounds."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        config = root / "faults.toml"
        config.write_text(f"[backend.local.faults]\ncrash = {crash}\nhang = {hang}\nseed = 11\n")
        budget = 5.0
        start = time.monotonic()
        result = deploy(root / "runs", "--config", str(config), "--run-name", "f",
                        "--actors", str(actors), "--max-rounds", str(rounds), *SMALL,
                        "--call-timeout-s", "5", "--call-retries", "10", "--budget", str(budget),
                        "--keep-warm", "-1", timeout=3600)
        wall = time.monotonic() - start
        run_dir = root / "runs" / "f"
        rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
        expected = actors * 2 * 32
        summary = json.loads((run_dir / "summary.json").read_text())
        ledger_cost = sum(r["cost"] for r in read_ledger(run_dir / "ledger.jsonl"))
        report = {
            "rounds_asked": rounds, "rounds_completed": len(rows),
            "stop_reason": summary["stop_reason"], "exit_code": result.returncode,
            "failed_calls_retried": sum(r["failed_calls"] for r in rows),
            "rounds_with_a_fault": sum(1 for r in rows if r["failed_calls"]),
            "rounds_with_lost_or_double_trajectories":
                sum(1 for r in rows if r["env_steps"] != expected),
            "instances_billed": len(read_ledger(run_dir / "ledger.jsonl")),
            "cost": summary["cost"], "budget": budget,
            "budget_overruns": int(summary["cost"] > budget),
            "ledger_matches_cost": abs(ledger_cost - summary["cost"]) < 1e-9,
            "leftover_processes": len(runtime_pids(run_instance_ids(run_dir))),
            "wall_seconds": round(wall, 1),
        }
    print(json.dumps(report, indent=2))


@main.command()
@click.option("--runs", default=20, show_default=True)
@click.option("--seed", default=0, show_default=True)
def kills(runs: int, seed: int) -> None:
    """The driver SIGKILLed at random points, then resumed: same final state?"""
    args = ("--max-rounds", "3", "--actors", "2", "--target", "1000", "--steps-per-env", "128",
            "--scheduler", "adapt", "--max-actors", "3", "--normalize-obs", "--scale-rewards",
            "--budget", "1.0")
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "runs"
        start = time.monotonic()
        deploy(root, "--run-name", "ref", *args)
        reference_s = time.monotonic() - start
        reference = final_state(root / "ref")
        killed = mismatched = leftovers = overruns = resumed_ok = attempts = 0
        killed_after: dict[int, int] = {}  # rounds finished when the driver was killed
        while killed < runs and attempts < 2 * runs:  # a run may finish before its kill time
            name = f"k{attempts}"
            attempts += 1
            if not start_and_kill(root, name, rng.uniform(0.0, 0.9 * reference_s), *args):
                continue
            killed += 1
            metrics = root / name / "metrics.jsonl"
            done_rounds = len(metrics.read_text().splitlines()) if metrics.exists() else 0
            killed_after[done_rounds] = killed_after.get(done_rounds, 0) + 1
            done = resume(root / name)
            resumed_ok += done.returncode in (0, 1)
            diff = final_state(root / name).differences(reference)
            mismatched += bool(diff)
            if diff:
                print(f"{name}: {diff[:3]}", file=sys.stderr)
            leftovers += len(runtime_pids(run_instance_ids(root / name)))
            summary = json.loads((root / name / "summary.json").read_text())
            overruns += summary["cost"] > summary["budget"]
    print(json.dumps({"runs_started": attempts, "killed_and_resumed": killed,
                      "killed_after_rounds": dict(sorted(killed_after.items())),
                      "resumes_finished": resumed_ok, "final_state_mismatches": mismatched,
                      "leftover_processes": leftovers, "budget_overruns": overruns,
                      "reference_seconds": round(reference_s, 1)}, indent=2))


@main.command()
@click.option("--messages", default=10_000, show_default=True,
              help="of each kind: raw bytes, hostile Sample, hostile Learn")
@click.option("--unauthenticated", default=1_000, show_default=True)
def fuzz(messages: int, unauthenticated: int) -> None:
    """Malformed and hostile messages, and calls without the token."""
    token = contract_token()
    with tempfile.TemporaryDirectory() as tmp:
        backend = LocalBackend(BackendContext(runs_root=Path(tmp), run_id="fuzz"))
        [instance] = start(backend, [contract_spec(backend, role="any")])
        try:
            auth = (("authorization", f"Bearer {token}"),)
            codes: dict[str, int] = {}
            began = time.monotonic()
            with grpc.insecure_channel(instance.address) as channel:
                rng = random.Random(3)

                def count(code: grpc.StatusCode) -> None:
                    codes[code.name] = codes.get(code.name, 0) + 1

                for i in range(messages):
                    body = rng.randbytes(rng.choice((0, 1, 7, 64, 1000, 70_000)))
                    count(raw_call(channel, METHODS[i % len(METHODS)], body, auth))
                many = settings(max_examples=messages, deadline=None, database=None,
                                suppress_health_check=list(HealthCheck))
                many(given(sample_requests())(
                    lambda request: count(raw_call(channel, "Sample", request, auth))))()
                many(given(learn_chunks())(
                    lambda chunks: count(raw_call(channel, "Learn", chunks, auth))))()
                refused = 0
                for i in range(unauthenticated):
                    forged = f"Bearer {rng.randbytes(16).hex()}"
                    bad = () if i % 3 == 0 else (("authorization", forged),)
                    code = raw_call(channel, METHODS[i % len(METHODS)], b"", bad)
                    refused += code == grpc.StatusCode.UNAUTHENTICATED
            still_serves(instance, token)
            print(json.dumps({"messages": sum(codes.values()), "status_codes": codes,
                              "runtime_errors": codes.get("INTERNAL", 0) + codes.get("UNKNOWN", 0),
                              "unauthenticated_calls": unauthenticated,
                              "unauthenticated_refused": refused, "still_serving": True,
                              "seconds": round(time.monotonic() - began, 1)}, indent=2))
        finally:
            backend.stop([instance.handle])


@main.command(name="all")
@click.pass_context
def run_all(ctx: click.Context) -> None:
    """All three, with their defaults."""
    ctx.invoke(fuzz)
    ctx.invoke(faults)
    ctx.invoke(kills)


if __name__ == "__main__":
    main()
