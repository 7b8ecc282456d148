"""The backend contract, run for real against an embedded local Ray."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from minions.backend import BackendContext, LaunchSpec
from minions.testing.backend_contract import BackendContract, contract_spec
from minions_ray import procs
from minions_ray.backend import EMBEDDED_RECORD, RayBackend


@pytest.fixture(scope="module")
def embedded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RayBackend]:
    """One embedded Ray for the module (it takes seconds to start on 2 cores)."""
    root = tmp_path_factory.mktemp("ray") / "runs"
    backend = RayBackend(BackendContext(runs_root=root, run_id="contract"))
    backend.find("contract")  # nothing started yet: find must not start Ray for this
    assert backend._temp_dir is None, "find on an unstarted embedded Ray must not start one"
    backend._connect()
    yield backend
    temp_dir = backend._temp_dir
    assert temp_dir
    backend.close()
    assert procs.cluster_pids(temp_dir) == [], "close() leaves no process of the embedded Ray"
    assert not (root / "contract" / EMBEDDED_RECORD).exists(), "close() removes its record"


class TestRayBackendContract(BackendContract):
    @pytest.fixture
    def backend(self, embedded: RayBackend) -> RayBackend:
        return embedded

    @pytest.fixture
    def broken_spec(self, backend: RayBackend) -> LaunchSpec:
        return contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")


def test_the_embedded_ray_runs_on_loopback(embedded: RayBackend) -> None:
    import ray

    nodes = ray.nodes()
    assert nodes and all(n["NodeManagerAddress"] == "127.0.0.1" for n in nodes), nodes
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    record = embedded.context.runs_root / "contract" / EMBEDDED_RECORD
    assert record.stat().st_mode & 0o777 == 0o600, "the embedded Ray's record is private"


def test_doctor_checks_the_cluster_and_worker_versions(embedded: RayBackend) -> None:
    checks = {c.name: c for c in embedded.doctor()}
    assert set(checks) == {"price sheet", "cluster", "resources", "worker versions"}
    assert all(c.ok for c in checks.values()), checks
    assert "minions 0.1.0" in checks["worker versions"].detail


def test_the_default_price_sheet_says_it_is_a_stand_in(embedded: RayBackend) -> None:
    assert "no price set" in embedded.price_sheet().name
    priced = RayBackend(BackendContext(Path("/nonexistent"), {
        "node_type": "m7i.xlarge", "vcpu_hour": 0.05, "gb_hour": 0.005, "as_of": "2026-01"}))
    sheet = priced.price_sheet()
    assert "m7i.xlarge" in sheet.name and sheet.vcpu_second == pytest.approx(0.05 / 3600)
