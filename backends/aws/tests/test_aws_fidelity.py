"""What real AWS refuses or needs that moto does not: ListTasks filters, private subnets,
denied calls, ECR names, the stack's defaults, and the driver's least-privilege policy.
Real boto3 against the emulator (moto behind the fault proxy)."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path
from typing import Any

import boto3
import botocore.loaders
import pytest
import yaml
from aws_emulator import (
    CLUSTER,
    DENIED,
    IMAGE,
    REGION,
    DataPlane,
    FaultProxy,
    MotoAws,
    make_backend,
)
from botocore.exceptions import ClientError

from minions.backend import InstanceState
from minions.errors import LaunchError
from minions.testing.backend_contract import contract_spec
from minions_aws import AwsBackend
from minions_aws.config import AwsOptions
from minions_aws.taskdef import TaskShape

ROOT = Path(__file__).resolve().parents[3]
TEMPLATE = ROOT / "infra" / "aws" / "minions.yaml"
README = ROOT / "infra" / "aws" / "README.md"
SOURCES = ROOT / "backends" / "aws" / "minions_aws"


# ----------------------------------------------------------------------------- ListTasks
def test_list_tasks_refuses_started_by_with_another_filter(proxy: FaultProxy,
                                                           aws: dict[str, Any]) -> None:
    # "When you specify startedBy as the filter, it must be the only filter that you use"
    # (botocore data/ecs/2014-11-13/service-2.json, ListTasksRequest.startedBy)
    ecs = boto3.client("ecs", endpoint_url=proxy.url, region_name=REGION)
    with pytest.raises(ClientError) as caught:
        ecs.list_tasks(cluster=CLUSTER, startedBy="run", desiredStatus="RUNNING")
    assert caught.value.response["Error"]["Code"] == "InvalidParameterException"
    assert ecs.list_tasks(cluster=CLUSTER, startedBy="run")["taskArns"] == []


def test_find_by_run_lists_by_started_by_alone_and_skips_stopped_tasks(
        backend: AwsBackend, proxy: FaultProxy, plane: DataPlane) -> None:
    plane.paused = True                      # control plane only
    handles = backend.place([contract_spec(backend), contract_spec(backend)])
    try:
        assert {h.instance_id for h in backend.find("contract")} == \
            {h.instance_id for h in handles}
        assert {h.instance_id for h in handles} <= {h.instance_id for h in backend.find()}
    finally:
        backend.stop(handles)
    assert backend.find("contract") == []
    assert proxy.plan.calls["ListTasks"] >= 3


# ----------------------------------------------------------------------------- denied calls
def test_a_denied_describe_task_definition_is_an_error_not_a_new_revision(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy) -> None:
    backend = make_backend(tmp_path, aws)
    proxy.plan.inject("DescribeTaskDefinition", DENIED)
    try:
        with pytest.raises(LaunchError, match=r"ecs:DescribeTaskDefinition") as caught:
            backend.definitions.arn(TaskShape("actor", 1024, 2048, 0, IMAGE))
    finally:
        backend.close()
    assert "DriverPolicy" in str(caught.value)
    assert proxy.plan.calls["RegisterTaskDefinition"] == 0


def test_a_missing_task_definition_is_registered_once(tmp_path: Path, aws: dict[str, Any],
                                                      proxy: FaultProxy) -> None:
    backend = make_backend(tmp_path, aws)
    shape = TaskShape("actor", 1024, 2048, 0, IMAGE.replace(":test", ":fidelity"))
    try:
        first = backend.definitions.arn(shape)
        other = make_backend(tmp_path, aws)
        try:
            assert other.definitions.arn(shape) == first      # found, not registered again
        finally:
            other.close()
    finally:
        backend.close()
    assert proxy.plan.calls["RegisterTaskDefinition"] == 1


# ----------------------------------------------------------------------------- private subnets
def _egress(tmp_path: Path, aws: dict[str, Any], **overrides: Any) -> Any:
    backend = make_backend(tmp_path, {**aws, **overrides})
    try:
        return {c.name: c for c in backend.doctor()}.get("private egress")
    finally:
        backend.close()


def test_doctor_finds_private_ips_on_subnets_with_no_way_out(
        tmp_path: Path, aws: dict[str, Any], moto: MotoAws) -> None:
    seeded = _egress(tmp_path, aws)
    assert seeded is not None and seeded.ok, seeded       # the seeded VPC has endpoints
    check = _egress(tmp_path, aws, subnets=[moto.add_vpc("10.91.0.0/16")])
    assert check is not None and not check.ok
    assert "no NAT route" in check.detail and "ecr.dkr" in check.detail
    assert "PrivateSubnets=nat" in check.fix and "assign_public_ip = true" in check.fix
    natted = _egress(tmp_path, aws, subnets=[moto.add_vpc("10.92.0.0/16", nat=True)])
    assert natted is not None and natted.ok, natted
    assert _egress(tmp_path, aws, assign_public_ip=True) is None


def test_a_task_without_a_public_ip_that_cannot_pull_says_so(
        backend: AwsBackend, moto: MotoAws, plane: DataPlane) -> None:
    plane.paused = True
    [handle] = backend.place([contract_spec(backend)])
    # what ECS says when the image pull times out (stop code TaskFailedToStart):
    # https://docs.aws.amazon.com/AmazonECS/latest/developerguide/stopped-task-error-codes.html
    moto.client("ecs").stop_task(
        cluster=CLUSTER, task=handle.private["task_arn"],
        reason="CannotPullContainerError: pull image manifest has been retried 5 time(s): "
               "failed to resolve ref: dial tcp 52.0.0.1:443: i/o timeout")
    [seen] = backend.observe([handle])
    assert seen.state is InstanceState.FAILED
    assert "CannotPullContainerError" in seen.reason and "no public IP" in seen.reason
    assert "PrivateSubnets=" in seen.reason
    pending = backend._observation(handle, {"lastStatus": "PROVISIONING",
                                            "desiredStatus": "RUNNING"}, None)
    assert pending.state is InstanceState.PENDING and "no public IP" in pending.reason


# ----------------------------------------------------------------------------- the stack
class _Loader(yaml.SafeLoader):
    """YAML with CloudFormation's short tags (!Ref, !Sub ...) kept as {tag: value}."""


def _tag(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.ScalarNode):
        value: Any = loader.construct_scalar(node)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_mapping(node, deep=True)
    return {suffix: value}


_Loader.add_multi_constructor("!", _tag)


def _template() -> dict[str, Any]:
    return yaml.load(TEMPLATE.read_text(), Loader=_Loader)  # a SafeLoader


def test_the_default_log_group_is_the_stacks() -> None:
    group = _template()["Resources"]["FunctionLogGroup"]["Properties"]["LogGroupName"]
    stack = AwsOptions.cluster          # the README deploys the stack as "minions"
    assert group["Sub"].replace("${AWS::StackName}", stack) == AwsOptions.log_group


def test_the_repository_name_is_lowercase_as_ecr_requires() -> None:
    template = _template()
    name = template["Resources"]["Repository"]["Properties"]["RepositoryName"]
    assert name == {"Ref": "RepositoryName"}      # not the stack name: it may have capitals
    parameter = template["Parameters"]["RepositoryName"]
    shape = botocore.loaders.Loader().load_service_model("ecr", "service-2")["shapes"][
        "RepositoryName"]
    assert parameter["AllowedPattern"] == f"^{shape['pattern']}$".replace(r"\/", "/")
    allowed = re.compile(parameter["AllowedPattern"])
    assert allowed.match(parameter["Default"]) and not allowed.match("Minions")


# ----------------------------------------------------------------------------- the policy
IAM_PREFIX = {"service-quotas": "servicequotas"}
IMPLIED = {"iam:PassRole", "ecs:TagResource"}
"""What RunTask and RegisterTaskDefinition need besides themselves: passing the two
roles, and tagging on create
(https://docs.aws.amazon.com/AmazonECS/latest/developerguide/supported-iam-actions-tagging.html)."""
FREE = {"sts:GetCallerIdentity"}
"""'No permissions are required to perform this operation' (botocore data/sts
GetCallerIdentity)."""


def _code_calls() -> set[str]:
    """service:Operation of every AWS call in minions_aws: `api.call("svc", "op")`, with
    the op a constant or a name a `for` loop takes from a tuple of constants, and
    `api.run_task(...)` (ecs:RunTask)."""
    calls: set[tuple[str, str]] = set()
    for path in sorted(SOURCES.glob("*.py")):
        tree = ast.parse(path.read_text())
        loops: dict[str, list[str]] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.For) and isinstance(node.target, ast.Name) and \
                    isinstance(node.iter, ast.Tuple):
                loops.setdefault(node.target.id, []).extend(
                    str(e.value) for e in node.iter.elts if isinstance(e, ast.Constant))
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
                continue
            if node.func.attr == "run_task" and path.name != "api.py":
                calls.add(("ecs", "run_task"))
            if node.func.attr != "call" or len(node.args) < 2:
                continue
            first, second = node.args[0], node.args[1]
            if not isinstance(first, ast.Constant):
                continue
            if isinstance(second, ast.Constant):
                calls.add((str(first.value), str(second.value)))
            elif isinstance(second, ast.Name):
                assert second.id in loops, f"{path.name}: cannot read the operation"
                calls |= {(str(first.value), op) for op in loops[second.id]}
    out = set()
    for service, operation in calls:
        api = boto3.client(service, region_name=REGION).meta.method_to_api_mapping
        out.add(f"{IAM_PREFIX.get(service, service)}:{api[operation]}")
    return out


def _policy_actions(document: dict[str, Any]) -> set[str]:
    actions: set[str] = set()
    for statement in document["Statement"]:
        assert statement["Effect"] == "Allow"
        value = statement["Action"]
        actions |= {value} if isinstance(value, str) else set(value)
    return actions


def test_the_driver_policy_allows_exactly_the_calls_the_backend_makes() -> None:
    calls = _code_calls()
    assert {"ecs:RunTask", "ecs:ListTasks", "ec2:DescribeRouteTables",
            "servicequotas:GetAWSDefaultServiceQuota"} <= calls
    policy = _template()["Resources"]["DriverPolicy"]["Properties"]["PolicyDocument"]
    assert _policy_actions(policy) == (calls - FREE) | IMPLIED


def test_the_readme_policy_is_the_stacks() -> None:
    text = README.read_text()
    block = re.search(r"```json\n(\{.*?\"Statement\".*?\})\n```", text, re.S)
    assert block, "infra/aws/README.md has no driver policy JSON"
    readme = _policy_actions(json.loads(block[1]))
    stack = _policy_actions(_template()["Resources"]["DriverPolicy"]["Properties"][
        "PolicyDocument"])
    assert readme == stack
