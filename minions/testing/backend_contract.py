"""The backend contract: one suite every backend runs against itself.

A backend's tests subclass `BackendContract` and provide two fixtures:

    @pytest.fixture
    def backend(self, tmp_path) -> Backend:
        # a backend whose BackendContext has runs_root and run_id set;
        # for a cloud, pointed at its emulator
        ...

    @pytest.fixture
    def broken_spec(self, backend) -> LaunchSpec:
        # a spec whose instance starts but never serves (dies at once), e.g.
        # contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")
        ...

Every test places real runtime instances through the backend, waits for
them the way the core does (`minions.placement.wait_ready`), calls them over
gRPC, and checks that nothing is left behind. Each rule that
docs/backends.md states is a test here, each assert says which rule broke,
and each test has its own time limit. A backend whose functions serve TLS
(`serves_public`) gets the contract certificate's key in its specs, and
every call is TLS to that certificate.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence

import numpy as np
import pytest

from minions.backend import Backend, Handle, InstanceState, LaunchSpec, Resources
from minions.client import FunctionClient
from minions.config import WorkloadConfig
from minions.errors import FunctionError, LaunchError
from minions.placement import Credentials, Ready, wait_ready
from minions.protocol import SampleTask
from minions.runtime.settings import RuntimeSettings
from minions.serde import content_hash
from minions.tls import RunCertificate, make_run_certificate
from minions.workload.envs import describe
from minions.workload.policy import ActorCritic
from minions.workload.state import weights_to_arrays

CONTRACT_TOKEN = "contract-token-0123456789abcdef"


def contract_token() -> str:
    return CONTRACT_TOKEN


_CERTIFICATE: list[RunCertificate] = []


def contract_certificate() -> RunCertificate:
    """One run certificate for the whole test session (making one takes milliseconds)."""
    if not _CERTIFICATE:
        _CERTIFICATE.append(make_run_certificate("contract-run", 3600))
    return _CERTIFICATE[0]


def contract_credentials(backend: Backend) -> Credentials:
    """The token and, for a backend that serves TLS, the certificate the core would pin."""
    cert = contract_certificate().cert_pem if backend.serves_public else None
    return Credentials(CONTRACT_TOKEN, cert)


def contract_spec(backend: Backend, role: str = "actor", **environment: str) -> LaunchSpec:
    """A spec as the core builds it (`RuntimeSettings.to_env`), with `environment`
    overriding single variables (a broken one, small limits for a test)."""
    run_id = backend.context.run_id or "contract-run"
    cert = contract_certificate() if backend.serves_public else None
    settings = RuntimeSettings(
        token=CONTRACT_TOKEN, run_id=run_id, role=role, idle_limit_s=60.0,
        max_lifetime_s=300.0,
        tls_cert=cert.cert_pem.decode() if cert else "",
        tls_key=cert.key_pem.decode() if cert else "")
    return LaunchSpec(run_id=run_id, role=role, resources=Resources(1.0, 1.0),
                      environment={**settings.to_env(), **environment},
                      secrets=settings.secrets(), expires_at=time.time() + 300)


def start(backend: Backend, specs: Sequence[LaunchSpec], timeout_s: float = 60.0
          ) -> list[Ready]:
    """Place `specs` and wait for them as the core does; stops them all if one fails."""
    handles = backend.place(specs)
    results = wait_ready(backend, handles, timeout_s, contract_credentials(backend))
    errors = [r for r in results if isinstance(r, LaunchError)]
    if errors:
        backend.stop(handles)
        raise errors[0]
    return [r for r in results if isinstance(r, Ready)]


def tiny_sample(instance: Ready, credentials: Credentials) -> int:
    """One real Sample call on CartPole; returns the env steps it sampled."""
    cfg = WorkloadConfig(hidden_sizes=(8,))
    model = ActorCritic(describe(cfg.env_id), cfg.hidden_sizes)
    weights = weights_to_arrays(model)
    client = FunctionClient(instance.instance_id, instance.address, credentials.token, 60.0,
                            credentials.tls_cert)
    try:
        result = client.sample(SampleTask(cfg, content_hash(weights), None, 1, 2, 8), weights)
    finally:
        client.close()
    assert result.rollout["obs"].shape == (8, 2, 4), "Sample answered a malformed rollout"
    assert np.isfinite(result.rollout["values"]).all(), "Sample answered non-finite values"
    return result.stats.env_steps


def ids(handles: Sequence[Handle]) -> set[str]:
    return {h.instance_id for h in handles}


@pytest.mark.timeout(180)
class BackendContract:
    """Subclass and provide the `backend` and `broken_spec` fixtures."""

    def test_price_sheet_is_dated_and_positive(self, backend: Backend) -> None:
        for role in ("actor", "learner"):
            prices = backend.price_sheet_for(role)
            assert prices.vcpu_second > 0 and prices.gb_second >= 0, \
                f"price_sheet_for({role!r}) must price a vCPU-second above 0"
            assert prices.as_of and prices.source, \
                f"price_sheet_for({role!r}) must say when its prices were read, and where"
            one = Resources(1.0, 1.0)
            assert prices.cost(one, 10.0) == pytest.approx(
                prices.rate(one) * prices.billed_seconds(10)), "cost = rate x billed seconds"

    def test_place_returns_at_once_with_serialisable_handles(self, backend: Backend) -> None:
        spec = contract_spec(backend)
        before = time.time()
        handles = backend.place([spec])
        placed_in = time.time() - before
        try:
            [handle] = handles
            assert placed_in < 30.0, f"place must not wait for readiness ({placed_in:.1f} s)"
            assert (handle.run_id, handle.role) == (spec.run_id, spec.role), \
                "a Handle carries the run and role of its spec"
            assert before - 1 <= handle.requested_at <= time.time() + 1, \
                "Handle.requested_at is the placement request, in epoch seconds"
            assert json.loads(json.dumps(handle.to_record())) == handle.to_record(), \
                "a Handle (its private data included) must be JSON-serialisable"
            assert Handle.from_record(handle.to_record()) == handle, \
                "Handle.from_record(to_record()) must give the same handle back"
            [seen] = backend.observe([handle])
            assert seen.state in (InstanceState.PENDING, InstanceState.RUNNING), \
                f"a new instance must be pending or running, not {seen.state}"
        finally:
            backend.stop(handles)

    def test_place_serve_find_stop(self, backend: Backend) -> None:
        credentials = contract_credentials(backend)
        ready = start(backend, [contract_spec(backend), contract_spec(backend)])
        handles = [r.handle for r in ready]
        try:
            seen = backend.observe(handles)
            assert len(seen) == 2, "observe answers one Observation per handle, in order"
            assert all(o.state == InstanceState.RUNNING and o.address for o in seen), \
                f"a serving instance must be observed RUNNING with its address: {seen}"
            assert [o.address for o in seen] == [r.address for r in ready], \
                "observe must keep giving the address the instance serves on"
            assert tiny_sample(ready[0], credentials) == 16, "the instance must really serve"
            found = backend.find(handles[0].run_id)
            assert ids(found) == ids(handles), "find(run_id) lists exactly the run's instances"
            assert all(h.expires_at is not None for h in found), \
                "found handles carry expires_at (gc on start removes expired ones)"
        finally:
            backend.stop(handles)
        assert backend.find(handles[0].run_id) == [], "nothing of the run is found after stop"
        assert all(o.state == InstanceState.STOPPED for o in backend.observe(handles)), \
            "a stopped instance is observed STOPPED"

    def test_the_environment_reaches_the_runtime_unchanged(self, backend: Backend) -> None:
        [learner] = start(backend, [contract_spec(backend, role="learner")])
        try:
            with pytest.raises(FunctionError, match="FAILED_PRECONDITION"):
                tiny_sample(learner, contract_credentials(backend))
        finally:
            backend.stop([learner.handle])

    def test_stop_is_idempotent(self, backend: Backend) -> None:
        [ready] = start(backend, [contract_spec(backend)])
        backend.stop([ready.handle])
        backend.stop([ready.handle])  # must not raise for an instance that is gone
        [seen] = backend.observe([ready.handle])
        assert seen.state == InstanceState.STOPPED, "observe of a stopped instance: STOPPED"

    def test_find_all_runs_sees_every_run(self, backend: Backend) -> None:
        spec = contract_spec(backend)
        other = dataclasses.replace(spec, run_id=spec.run_id + "-other")
        ready = start(backend, [spec, other])
        handles = [r.handle for r in ready]
        try:
            runs = {h.run_id for h in backend.find(None)}
            assert {spec.run_id, other.run_id} <= runs, "find(None) lists every run's instances"
        finally:
            backend.stop(handles)
        assert not ids(backend.find(None)) & ids(handles), "stop removes them from find(None)"

    def test_dead_instance_is_reported_fast(self, backend: Backend,
                                            broken_spec: LaunchSpec) -> None:
        handles = backend.place([broken_spec])
        start_s = time.monotonic()
        try:
            [result] = wait_ready(backend, handles, 60.0, contract_credentials(backend))
        finally:
            backend.stop(handles)
        assert isinstance(result, LaunchError), "an instance that never serves is an error"
        assert time.monotonic() - start_s < 30.0, "a dead instance must not wait out the timeout"
        assert str(result), "the error says why (the platform's reason, or its log)"
