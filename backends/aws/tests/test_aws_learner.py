"""The learner on Fargate CPU or, by config, as an ECS task on a GPU capacity provider."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from aws_emulator import FaultProxy, MotoAws, make_backend

from minions.backend import InstanceState, Resources
from minions.errors import ConfigError
from minions.testing.backend_contract import contract_spec, start


def test_the_gpu_learner_runs_on_the_gpu_capacity_provider(
        tmp_path: Path, aws: dict[str, Any], moto: MotoAws, proxy: FaultProxy) -> None:
    provider = moto.add_gpu_capacity()
    backend = make_backend(tmp_path, {**aws, "learner": "gpu", "gpu_capacity_provider": provider,
                                      "learner_image": aws["image"] + "-cuda"})
    spec = replace(contract_spec(backend, role="learner"), resources=Resources(2.0, 4.0, 1))
    [ready] = start(backend, [spec])
    learner = ready.handle
    try:
        [seen] = backend.observe([learner])
        assert seen.state == InstanceState.RUNNING and seen.address == ready.address
        assert learner.resources == Resources(2.0, 4.0, 1)
        body = proxy.plan.bodies["RunTask"][0]
        assert body["capacityProviderStrategy"] == [{"capacityProvider": provider, "weight": 1}]
        assert "networkConfiguration" not in body          # host network on the instance
        definition = moto.client("ecs").describe_task_definition(
            taskDefinition=body["taskDefinition"])["taskDefinition"]
        container = definition["containerDefinitions"][0]
        assert container["resourceRequirements"] == [{"type": "GPU", "value": "1"}]
        assert container["image"].endswith("-cuda")
        assert definition["requiresCompatibilities"] == ["EC2"]
        assert definition["networkMode"] == "host"
        [listed] = backend.find("contract")
        assert listed.role == "learner" and listed.resources.gpus == 1
        assert listed.private["task_arn"] == learner.private["task_arn"]
    finally:
        backend.stop([learner])


def test_a_gpu_learner_without_gpus_or_provider_is_refused(tmp_path: Path,
                                                          aws: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match=r"gpu_capacity_provider.*is required"):
        make_backend(tmp_path, {**aws, "learner": "gpu"})
    backend = make_backend(tmp_path, {**aws, "learner": "gpu",
                                      "gpu_capacity_provider": "minions-gpu"})
    with pytest.raises(ConfigError, match=r"learner_gpus.*--learner-gpus 1"):
        backend.place([contract_spec(backend, role="learner")])


def test_the_cpu_learner_runs_on_fargate_on_demand_even_with_spot_actors(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy) -> None:
    backend = make_backend(tmp_path, {**aws, "capacity": "FARGATE_SPOT"})
    spec = replace(contract_spec(backend, role="learner"), resources=Resources(2.0, 4.0))
    [ready] = start(backend, [spec])
    try:
        body = proxy.plan.bodies["RunTask"][0]
        assert body["capacityProviderStrategy"] == [{"capacityProvider": "FARGATE", "weight": 1}]
        assert backend.price_sheet_for("learner").name.startswith(
            "AWS Fargate (Linux/x86, on-demand")
    finally:
        backend.stop([ready.handle])
