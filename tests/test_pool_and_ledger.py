"""The warm pool and the ledger, on real local instances."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from minions.backend import (
    BackendContext,
    Handle,
    InstanceState,
    LaunchSpec,
    PriceSheet,
    Resources,
)
from minions.billing import Ledger, read_ledger
from minions.errors import LaunchError, PoolClosedError
from minions.placement import Ready
from minions.pool import WarmPolicy, WarmPool, Worker
from minions.testing.backend_contract import contract_credentials, contract_spec, tiny_sample
from minions_local import LocalBackend
from tests.conftest import runtime_pids

PRICES = PriceSheet("test", vcpu_second=1e-3, gb_second=1e-4, granularity_s=1.0,
                    minimum_s=2.0, as_of="test", source="test")


def make_pool(backend: LocalBackend, tmp_path: Path, policy: WarmPolicy) -> WarmPool:
    ledger = Ledger(PRICES, tmp_path / "ledger.jsonl")
    return WarmPool(backend, ledger, lambda role: contract_spec(backend, role),
                    contract_credentials(backend), policy, launch_timeout_s=60.0)


def sample_on(pool: WarmPool, worker: Worker) -> int:
    """One real Sample call on the worker's instance."""
    return tiny_sample(Ready(worker.handle, worker.address, worker.ready_seconds),
                       pool.credentials)


def test_price_sheet_rounds_up_and_applies_the_minimum() -> None:
    one = Resources(2.0, 4.0)
    assert PRICES.billed_seconds(0.2) == 2.0
    assert PRICES.billed_seconds(2.01) == 3.0
    assert PRICES.billed_seconds(5.0) == 5.0
    assert PRICES.cost(one, 5.0) == pytest.approx(5.0 * (2 * 1e-3 + 4 * 1e-4))


def test_warm_instance_serves_the_next_round_and_its_idle_time_is_billed(
        local_backend: LocalBackend, tmp_path: Path) -> None:
    pool = make_pool(local_backend, tmp_path, WarmPolicy(keep=-1, ttl_s=30.0))
    try:
        [first] = pool.acquire("actor", 1)
        assert first.ready_seconds > 0
        sample_on(pool, first)
        pool.ledger.busy(first.instance_id, 0.05)
        pool.release([first])
        time.sleep(1.5)                                    # warm and idle, billed
        [again] = pool.acquire("actor", 1)
        assert again.instance_id == first.instance_id      # no new launch
        assert again.ready_seconds == 0.0
        assert pool.stats.launched == 1 and pool.stats.warm_hits == 1
        sample_on(pool, again)
        pool.release([again])
    finally:
        pool.close()
    [record] = read_ledger(tmp_path / "ledger.jsonl")
    assert record["instance_id"] == first.instance_id
    assert record["idle_seconds"] > 1.5                    # the warm wait is in the bill
    assert record["billed_seconds"] >= record["life_seconds"]
    assert record["cost"] == pytest.approx(
        record["billed_seconds"] * PRICES.rate(Resources(1.0, 1.0)))


def test_no_keep_policy_terminates_on_release(local_backend: LocalBackend,
                                              tmp_path: Path) -> None:
    pool = make_pool(local_backend, tmp_path, WarmPolicy(keep=0))
    workers = pool.acquire("actor", 2)
    pool.release(workers)
    assert pool.warm_count("actor") == 0
    seen = local_backend.observe([w.handle for w in workers])
    assert all(o.state == InstanceState.STOPPED for o in seen)
    pool.close()


def test_warm_instances_expire_after_their_ttl(local_backend: LocalBackend,
                                               tmp_path: Path) -> None:
    pool = make_pool(local_backend, tmp_path, WarmPolicy(keep=1, ttl_s=0.5))
    workers = pool.acquire("actor", 2)
    pool.release(workers)
    assert pool.warm_count("actor") == 1                  # keep=1: the other one stopped
    time.sleep(0.7)
    pool.reap()
    assert pool.warm_count("actor") == 0 and pool.stats.expired == 1
    assert local_backend.find(None) == []
    pool.close()


def test_partial_launch_failure_releases_what_started(local_backend: LocalBackend,
                                                      tmp_path: Path) -> None:
    specs = iter([contract_spec(local_backend), contract_spec(local_backend),
                  contract_spec(local_backend, MINIONS_MAX_LIFETIME_S="never")])
    ledger = Ledger(PRICES, tmp_path / "ledger.jsonl")
    pool = WarmPool(local_backend, ledger, lambda role: next(specs),
                    contract_credentials(local_backend), WarmPolicy(), launch_timeout_s=60.0)
    with pytest.raises(LaunchError, match="1 of 3 actor instances failed"):
        pool.acquire("actor", 3)
    assert local_backend.find(None) == []
    assert runtime_pids({i for i in ledger.lives}) == []
    assert len(read_ledger(tmp_path / "ledger.jsonl")) == 3   # all three billed, all closed
    pool.close()


def test_ledger_total_is_the_sum_of_its_records(local_backend: LocalBackend,
                                                tmp_path: Path) -> None:
    pool = make_pool(local_backend, tmp_path, WarmPolicy(keep=1, ttl_s=30))
    pool.release(pool.acquire("actor", 3))
    pool.release(pool.acquire("learner", 1))
    open_cost = pool.ledger.total()
    pool.close()
    records = read_ledger(tmp_path / "ledger.jsonl")
    assert len(records) == 4
    assert pool.ledger.total() == pytest.approx(sum(r["cost"] for r in records))
    assert pool.ledger.total() >= open_cost
    summary = pool.ledger.summary()
    assert summary["cost_actor"] + summary["cost_learner"] == pytest.approx(summary["cost"])


def test_prewarm_starts_in_the_background_and_acquire_uses_it(
        local_backend: LocalBackend, tmp_path: Path) -> None:
    pool = make_pool(local_backend, tmp_path, WarmPolicy(keep=-1, ttl_s=30.0))
    try:
        started = time.monotonic()
        pool.prewarm("actor", 2)
        assert time.monotonic() - started < 0.5          # it does not wait for the start
        workers = pool.acquire("actor", 2)
        assert pool.stats.launched == 2 and pool.stats.warm_hits == 2
        assert all(w.ready_seconds == 0.0 for w in workers)
        sample_on(pool, workers[0])
        pool.release(workers)
        pool.prewarm("learner", 1)
    finally:
        pool.close()          # refuses the learner's launch or, if it began, waits and stops it
    assert local_backend.find(None) == []
    records = read_ledger(tmp_path / "ledger.jsonl")
    assert len(records) in (2, 3) and not pool.ledger.open_lives()   # what started is billed


class SlowLaunchBackend(LocalBackend):
    """The real local backend, whose place signals when it begins and then waits for
    `proceed` before it starts the process: a placement caught in flight."""

    began = threading.Event()
    proceed = threading.Event()

    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        self.began.set()
        self.proceed.wait(30)
        return super().place(specs)


def test_close_stops_a_launch_in_flight_and_refuses_later_ones(tmp_path: Path) -> None:
    """A thread the caller never joined (a Ctrl-C inside executor.submit leaves one)
    relaunches while the run closes its pool: close must wait for that launch and
    stop it, and every later launch is refused, so nothing outlives the run."""
    backend = SlowLaunchBackend(BackendContext(runs_root=tmp_path / "runs", run_id="test-run"))
    pool = make_pool(backend, tmp_path, WarmPolicy(keep=-1, ttl_s=30.0))
    SlowLaunchBackend.proceed.set()         # the first launch goes straight through
    [warm] = pool.acquire("actor", 1)
    pool.release([warm])
    outcome: list[BaseException] = []

    def relaunch() -> None:
        try:
            pool.acquire("actor", 2)        # 1 warm + 1 new: the new one is in flight
        except BaseException as exc:       # the outcome is the assertion
            outcome.append(exc)

    SlowLaunchBackend.began.clear()
    SlowLaunchBackend.proceed.clear()
    thread = threading.Thread(target=relaunch)
    thread.start()
    assert SlowLaunchBackend.began.wait(30)
    closer = threading.Thread(target=pool.close)
    closer.start()
    time.sleep(0.3)
    assert closer.is_alive(), "close must wait for the launch in flight"
    SlowLaunchBackend.proceed.set()
    closer.join(60)
    thread.join(60)
    assert not closer.is_alive() and not thread.is_alive()
    assert len(outcome) == 1 and isinstance(outcome[0], PoolClosedError)
    assert backend.find(None) == []
    records = read_ledger(tmp_path / "ledger.jsonl")
    assert len(records) == 2                                    # both billed, both closed
    assert runtime_pids({r["instance_id"] for r in records}) == []
    with pytest.raises(PoolClosedError, match="the run is ending"):
        pool.acquire("actor", 1)
    pool.release([warm])                                        # a late release keeps nothing
    assert pool.warm_count("actor") == 0
