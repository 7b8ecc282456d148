"""Throttling, capacity failures, partial launches, batching and Spot interruptions,
injected by the fault proxy in front of moto."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from aws_emulator import (
    CAPACITY,
    CAPACITY_REASON,
    PASS,
    THROTTLE,
    DataPlane,
    FaultProxy,
    MotoAws,
    make_backend,
)

from minions.backend import Handle, InstanceState, Resources
from minions.errors import BackendError, LaunchError
from minions.placement import wait_ready
from minions.testing.backend_contract import (
    contract_credentials,
    contract_spec,
    contract_token,
    start,
    tiny_sample,
)
from minions_aws import AwsBackend
from minions_aws.api import TokenBucket


def test_throttled_run_task_is_retried_with_one_token_and_counted(
        backend: AwsBackend, proxy: FaultProxy, moto: MotoAws) -> None:
    proxy.plan.inject("RunTask", THROTTLE, THROTTLE)
    proxy.plan.inject("DescribeTasks", THROTTLE)
    [ready] = start(backend, [contract_spec(backend)])
    try:
        assert backend.api.retries["ThrottlingException"] == 3
        bodies = proxy.plan.bodies["RunTask"]
        assert len(bodies) == 3 and len({b["clientToken"] for b in bodies}) == 1
        assert moto.running_tasks("contract") == [ready.handle.private["task_arn"]]
    finally:
        backend.stop([ready.handle])


def test_throttling_past_the_attempts_is_a_launch_error(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy, moto: MotoAws) -> None:
    backend = make_backend(tmp_path, {**aws, "api_attempts": 3})
    proxy.plan.inject("RunTask", THROTTLE, THROTTLE, THROTTLE)
    with pytest.raises(LaunchError, match=r"ThrottlingException.*after 2 throttled"):
        backend.place([contract_spec(backend)])
    assert proxy.plan.calls["RunTask"] == 3
    assert moto.running_tasks("contract") == []


def test_an_error_that_is_not_transient_is_raised_at_once_with_its_fix(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy) -> None:
    backend = make_backend(tmp_path, {**aws, "cluster": "no-such-cluster"})
    with pytest.raises(LaunchError, match=r"ClusterNotFoundException.*deploy infra/aws"):
        backend.place([contract_spec(backend)])
    assert proxy.plan.calls["RunTask"] == 1
    assert sum(backend.api.retries.values()) == 0


def test_a_capacity_failure_is_reported_plainly(backend: AwsBackend, proxy: FaultProxy,
                                                moto: MotoAws) -> None:
    proxy.plan.inject("RunTask", CAPACITY)
    with pytest.raises(LaunchError) as caught:
        backend.place([contract_spec(backend), contract_spec(backend)])
    message = str(caught.value)
    assert "could not start 2 of 2 actor tasks" in message
    assert CAPACITY_REASON in message and "add subnets in more zones" in message
    assert contract_token() not in message
    assert moto.running_tasks("contract") == []


def test_a_partial_launch_stops_what_started(backend: AwsBackend, proxy: FaultProxy,
                                             moto: MotoAws, plane: DataPlane) -> None:
    first = contract_spec(backend)
    second = contract_spec(backend, MINIONS_IDLE_LIMIT_S="61")   # its own RunTask call
    proxy.plan.inject("RunTask", PASS, CAPACITY)
    with pytest.raises(LaunchError, match="Capacity is unavailable"):
        backend.place([first, second])
    assert proxy.plan.calls["RunTask"] == 2 and proxy.plan.calls["StopTask"] == 1
    assert moto.running_tasks("contract") == []


def test_run_task_batches_of_ten_with_network_tags_and_started_by(
        backend: AwsBackend, proxy: FaultProxy, plane: DataPlane, moto: MotoAws,
        aws: dict[str, Any]) -> None:
    plane.paused = True              # control plane only: no runtime processes
    specs = [contract_spec(backend) for _ in range(23)]
    handles = backend.place(specs)
    try:
        bodies = proxy.plan.bodies["RunTask"]
        assert [b["count"] for b in bodies] == [10, 10, 3]
        body = bodies[0]
        assert body["startedBy"] == "contract"
        assert {"key": "minions:run", "value": "contract"} in body["tags"]
        assert body["networkConfiguration"]["awsvpcConfiguration"] == {
            "subnets": aws["subnets"], "securityGroups": [aws["security_group"]],
            "assignPublicIp": "DISABLED"}
        assert body["capacityProviderStrategy"] == [{"capacityProvider": "FARGATE", "weight": 1}]
        env = {e["name"]: e["value"]
               for e in body["overrides"]["containerOverrides"][0]["environment"]}
        # the spec's environment, unchanged, and nothing the backend made up; its secrets
        # are in the task definition, as Secrets Manager references (test_aws_secrets.py)
        assert env == dict(specs[0].environment)
        assert len(moto.running_tasks("contract")) == 23
        assert {h.instance_id for h in backend.find("contract")} == \
            {h.instance_id for h in handles}
    finally:
        backend.stop(handles)
    assert moto.running_tasks("contract") == []


def test_the_task_definition_says_only_where_the_runtime_listens(
        backend: AwsBackend, proxy: FaultProxy, plane: DataPlane, moto: MotoAws) -> None:
    plane.paused = True
    handles = backend.place([contract_spec(backend, role="learner")])
    try:
        arn = proxy.plan.bodies["RunTask"][0]["taskDefinition"]
        definition = moto.client("ecs").describe_task_definition(
            taskDefinition=arn)["taskDefinition"]
        env = {e["name"]: e["value"] for e in
               definition["containerDefinitions"][0]["environment"]}
        assert env == {"MINIONS_HOST": "0.0.0.0", "MINIONS_PORT": "50051"}
    finally:
        backend.stop(handles)


def test_observe_is_one_describe_tasks_per_hundred_tasks_and_shared_by_threads(
        backend: AwsBackend, proxy: FaultProxy, plane: DataPlane, moto: MotoAws) -> None:
    plane.paused = True
    handles = backend.place([contract_spec(backend) for _ in range(105)])
    try:
        proxy.plan.calls.clear()
        seen = backend.observe(handles)
        assert proxy.plan.calls["DescribeTasks"] == 2, "105 tasks: two calls, 100 and 5"
        assert len(seen) == 105 and all(o.state is InstanceState.RUNNING for o in seen)
        proxy.plan.calls.clear()
        barrier = threading.Barrier(20)

        def one(handle: Handle) -> InstanceState:
            barrier.wait()
            [o] = backend.observe([handle])
            return o.state

        with ThreadPoolExecutor(20) as pool:
            states = list(pool.map(one, handles[:20]))
        assert states == [InstanceState.RUNNING] * 20
        assert proxy.plan.calls["DescribeTasks"] <= 3, \
            f"20 threads at once made {proxy.plan.calls['DescribeTasks']} DescribeTasks calls"
    finally:
        backend.stop(handles)
    proxy.plan.calls.clear()
    seen = backend.observe(handles)
    assert all(o.state is InstanceState.STOPPED for o in seen), "a stopped task is STOPPED"
    assert proxy.plan.calls["DescribeTasks"] == 2
    assert all("minions: terminated" in o.reason and "log" not in o.reason for o in seen)
    proxy.plan.calls.clear()
    backend.observe(handles)
    assert proxy.plan.calls["DescribeTasks"] == 0, "a stopped task is not described again"


def test_the_task_definition_is_registered_once_and_reused(
        tmp_path: Path, aws: dict[str, Any], plane: DataPlane) -> None:
    plane.paused = True
    first = make_backend(tmp_path, {**aws, "family_prefix": "minions-reuse"})
    handles = first.place([contract_spec(first)]) + first.place([contract_spec(first)])
    second = make_backend(tmp_path, {**aws, "family_prefix": "minions-reuse"})
    handles += second.place([contract_spec(second)])
    first.stop(handles)
    assert first.definitions.registered == 1 and second.definitions.registered == 0
    assert len({h.private["task_arn"].split("/")[1] for h in handles}) == 1   # one cluster


def test_run_task_pacing_keeps_under_the_rate() -> None:
    bucket = TokenBucket(rate=20.0, burst=2.0)
    start_s = time.monotonic()
    for _ in range(6):
        bucket.take(1)
    assert time.monotonic() - start_s >= 4 / 20 - 0.01    # 2 at once, then 20 a second


def test_a_spot_interruption_fails_the_instance_and_is_counted(
        tmp_path: Path, aws: dict[str, Any], moto: MotoAws, plane: DataPlane,
        proxy: FaultProxy) -> None:
    backend = make_backend(tmp_path, {**aws, "capacity": "FARGATE_SPOT"})
    [ready] = start(backend, [contract_spec(backend)])
    body = proxy.plan.bodies["RunTask"][0]
    assert body["capacityProviderStrategy"] == [{"capacityProvider": "FARGATE_SPOT",
                                                 "weight": 1}]
    assert tiny_sample(ready, contract_credentials(backend)) == 16
    [before] = backend.observe([ready.handle])
    assert before.state is InstanceState.RUNNING and not before.interrupted
    moto.interrupt(ready.handle.private["task_arn"])
    [seen] = backend.observe([ready.handle])
    assert seen.state == InstanceState.FAILED and seen.interrupted is True
    assert "SpotInterruption" in seen.reason
    assert backend.interruptions == 1 and ready.instance_id in backend.interrupted
    assert plane.wait_quiet() == []      # SIGTERM reached the runtime
    backend.stop([ready.handle])         # idempotent on a task Spot already stopped
    assert backend.find("contract") == []
    assert backend.interruptions == 1, "one interruption, however often it is seen"


def test_the_vcpu_quota_caps_max_instances(tmp_path: Path, aws: dict[str, Any],
                                           proxy: FaultProxy) -> None:
    fallback = make_backend(tmp_path, {**aws, "vcpu_quota": 6})
    assert fallback.max_instances(Resources(1.0, 2.0)) == 6     # moto has no Fargate quota
    assert "could not be read" in fallback.vcpu_quota()[1]
    proxy.plan.quota = 40.0
    quoted = make_backend(tmp_path, aws)
    assert quoted.max_instances(Resources(2.0, 4.0)) == 20
    assert quoted.max_instances(Resources(0.25, 0.5)) == 160
    assert quoted.vcpu_quota()[1] == "Service Quotas L-3032A538"


def test_a_dead_task_reports_its_stop_reason_and_log(backend: AwsBackend) -> None:
    spec = contract_spec(backend, MINIONS_MAX_LIFETIME_S="never")
    handles = backend.place([spec])
    try:
        [result] = wait_ready(backend, handles, 60.0, contract_credentials(backend))
    finally:
        backend.stop(handles)
    assert isinstance(result, LaunchError)
    message = str(result)
    assert "Essential container in task exited (exit code 2)" in message
    assert "MINIONS_MAX_LIFETIME_S" in message       # the runtime's own words, from its log
    assert contract_token() not in message
    [seen] = backend.observe(handles)
    # moto records no container exit code, so the task is STOPPED here (FAILED on AWS)
    assert seen.state in (InstanceState.STOPPED, InstanceState.FAILED)
    assert not seen.interrupted and "MINIONS_MAX_LIFETIME_S" in seen.reason


def test_an_invalid_size_names_the_valid_pairs(tmp_path: Path, aws: dict[str, Any],
                                               proxy: FaultProxy) -> None:
    from minions.errors import ConfigError

    backend = make_backend(tmp_path, {**aws, "sizing": "exact"})
    spec = replace(contract_spec(backend), resources=Resources(1.0, 1.5))
    with pytest.raises(ConfigError, match=r"1 vCPU with 1.5 GB is not a Fargate task size.*"
                       r"1 vCPU with 2 GB.*1 vCPU: 2-8 GB in 1 GB steps"):
        backend.place([spec])
    assert proxy.plan.calls["RunTask"] == 0


def test_stop_stops_the_tasks_even_when_describe_is_throttled_out(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy, plane: DataPlane,
        moto: MotoAws) -> None:
    plane.paused = True
    backend = make_backend(tmp_path, {**aws, "api_attempts": 2})
    handles = backend.place([contract_spec(backend), contract_spec(backend)])
    proxy.plan.inject("DescribeTasks", THROTTLE, THROTTLE)
    backend.stop(handles)
    assert proxy.plan.calls["StopTask"] == 2
    assert moto.running_tasks("contract") == []
    assert all(o.state == InstanceState.STOPPED for o in backend.observe(handles))


def test_observe_throttled_out_is_a_backend_error_that_names_the_call(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy, plane: DataPlane) -> None:
    plane.paused = True
    backend = make_backend(tmp_path, {**aws, "api_attempts": 2})
    handles = backend.place([contract_spec(backend)])
    try:
        proxy.plan.inject("DescribeTasks", THROTTLE, THROTTLE)
        with pytest.raises(BackendError, match=r"DescribeTasks failed.*ThrottlingException"):
            backend.observe(handles)
        [seen] = backend.observe(handles)           # the next round is a new call
        assert seen.state is InstanceState.RUNNING
    finally:
        backend.stop(handles)


def test_without_the_address_hook_a_task_is_called_at_its_private_ip(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy, plane: DataPlane,
        moto: MotoAws) -> None:
    plane.paused = True
    backend = make_backend(tmp_path, {**aws, "address_dir": None})
    handles = backend.place([contract_spec(backend) for _ in range(3)])
    try:
        proxy.plan.calls.clear()
        seen = backend.observe(handles)
        described = moto.client("ecs").describe_tasks(
            cluster="minions-test", tasks=[h.private["task_arn"] for h in handles])["tasks"]
        ips = {t["taskArn"]: d["value"] for t in described for a in t["attachments"]
               for d in a["details"] if d["name"] == "privateIPv4Address"}
        assert [o.address for o in seen] == [f"{ips[h.private['task_arn']]}:50051"
                                             for h in handles]
        assert dict(proxy.plan.calls) == {"DescribeTasks": 1}, "no EC2 call for a private IP"
    finally:
        backend.stop(handles)
