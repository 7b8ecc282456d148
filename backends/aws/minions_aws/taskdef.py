"""Task definitions: one family per role, image and size; one revision per run.

The family name carries the role, the size and a digest of the whole
definition but its secrets, so a family's revisions differ only in the
run's secret ARNs, and `find` can read a task's role and size from its
task definition ARN even after StopTask dropped its tags.

Why a revision per run: ECS injects a secret only from the task
definition (`containerDefinitions[].secrets`, botocore ecs service-2.json
shape `Secret`); RunTask's `ContainerOverride` has no `secrets`. A run's
secret ARNs are fixed for the run (secrets.py), so each run registers one
revision per shape it places (tagged with the run id) and every RunTask of
the run uses it; a second backend of the same run (a resumed driver) finds
it as the family's latest ACTIVE revision and reuses it. Families stay few
(no family per run), and concurrent runs never share a revision.
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from minions.backend import platform_environment
from minions.errors import LaunchError
from minions_aws.api import AwsApi, ClientError, error_code
from minions_aws.config import AwsOptions

CONTAINER = "runtime"
"""The one container of every task: `python -m minions.runtime` in the function image."""
LOG_STREAM_PREFIX = "minions"
_FAMILY = re.compile(r"^(?P<prefix>.+)-(?P<role>actor|learner)-c(?P<cpu>\d+)-m(?P<mem>\d+)"
                     r"-g(?P<gpus>\d+)-[0-9a-f]{10}$")


@dataclass(frozen=True)
class TaskShape:
    """What a task definition fixes: role, size and, for the GPU learner, its GPUs."""

    role: str
    cpu_units: int
    memory_mib: int
    gpus: int = 0
    image: str = ""

    @property
    def on_gpu_capacity(self) -> bool:
        return self.gpus > 0


def parse_family(family: str) -> TaskShape | None:
    """The shape a family name records, or None for a family that is not ours."""
    match = _FAMILY.match(family)
    if not match:
        return None
    return TaskShape(match["role"], int(match["cpu"]), int(match["mem"]), int(match["gpus"]))


def definition(options: AwsOptions, shape: TaskShape, secrets: Mapping[str, str] | None = None,
               run_id: str = "") -> dict[str, Any]:
    """The RegisterTaskDefinition parameters for `shape` (family included), with
    `secrets` (secret ARN by environment name) in the container definition."""
    container: dict[str, Any] = {
        "name": CONTAINER,
        "image": shape.image,
        "essential": True,
        # the emulator needs container memory besides task memory; AWS accepts both
        "memory": shape.memory_mib,
        "portMappings": [{"containerPort": options.port, "protocol": "tcp"}],
        # what the platform decides: where the runtime listens; the run's settings
        # (role included) come with each RunTask as overrides (spec.environment)
        "environment": [{"name": k, "value": v} for k, v in
                        sorted(platform_environment("0.0.0.0", options.port).items())],
        # Spot gives 2 minutes; the runtime stops within a second of SIGTERM
        "stopTimeout": 30,
    }
    if options.log_group:
        container["logConfiguration"] = {"logDriver": "awslogs", "options": {
            "awslogs-group": options.log_group, "awslogs-region": options.region,
            "awslogs-stream-prefix": LOG_STREAM_PREFIX}}
    if shape.gpus:
        container["resourceRequirements"] = [{"type": "GPU", "value": str(shape.gpus)}]
    body: dict[str, Any] = {
        # A task on EC2 capacity gets no public IP under awsvpc: the GPU learner uses the
        # instance's network (one learner per instance) and is called at the instance's IP.
        "networkMode": "host" if shape.on_gpu_capacity else "awsvpc",
        "requiresCompatibilities": ["EC2"] if shape.on_gpu_capacity else ["FARGATE"],
        "cpu": str(shape.cpu_units),
        "memory": str(shape.memory_mib),
        "runtimePlatform": {"operatingSystemFamily": "LINUX",
                            "cpuArchitecture": options.cpu_architecture},
        "containerDefinitions": [container],
    }
    if options.execution_role_arn:
        body["executionRoleArn"] = options.execution_role_arn
    if options.task_role_arn:
        body["taskRoleArn"] = options.task_role_arn
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:10]
    family = (f"{options.family_prefix}-{shape.role}-c{shape.cpu_units}-m{shape.memory_mib}"
              f"-g{shape.gpus}-{digest}")
    if secrets:
        # ECS reads each with the execution role at task start (botocore ecs
        # service-2.json, `ContainerDefinition.secrets` / `Secret`: valueFrom is the full ARN)
        container["secrets"] = secret_list(secrets)
    tags = [{"key": "minions:role", "value": shape.role}]
    if run_id:
        tags.append({"key": "minions:run", "value": run_id})
    return {"family": family, **body, "tags": tags}


def secret_list(secrets: Mapping[str, str]) -> list[dict[str, str]]:
    return [{"name": k, "valueFrom": v} for k, v in sorted(secrets.items())]


NOT_FOUND = "Unable to describe task definition"
"""What ECS answers (a ClientException) to DescribeTaskDefinition of a family it has
never registered; moto answers the same (moto/ecs/exceptions.py,
TaskDefinitionNotFoundException)."""


def missing(exc: ClientError) -> bool:
    """True when DescribeTaskDefinition failed because the family does not exist; any other
    failure (a denied call above all) must not be taken as 'register a new one'."""
    return error_code(exc) == "ClientException" and NOT_FOUND.lower() in str(exc).lower()


def describe_failure(family: str, exc: ClientError) -> str:
    code = error_code(exc)
    if code in ("AccessDeniedException", "AccessDenied", "UnauthorizedOperation"):
        fix = ("allow ecs:DescribeTaskDefinition (and ecs:RegisterTaskDefinition) to the "
               "driver: the DriverPolicy of infra/aws/minions.yaml, or the policy in "
               "infra/aws/README.md")
    else:
        fix = "run `minions doctor --backend aws`"
    return (f"DescribeTaskDefinition of {family} failed: {exc}. It is not taken as a missing "
            f"family (that would register a new revision on every run). Fix: {fix}")


class TaskDefinitions:
    """Registered task definitions of this backend, by family."""

    def __init__(self, api: AwsApi, options: AwsOptions) -> None:
        self.api = api
        self.options = options
        self._arns: dict[str, str] = {}
        self._lock = threading.Lock()
        self.registered = 0
        """How many this backend registered (the rest existed already)."""

    def arn(self, shape: TaskShape, secrets: Mapping[str, str] | None = None,
            run_id: str = "") -> str:
        """The revision for `shape` that references these secrets (secret ARN by
        environment name): the family's latest when it does and is ACTIVE, else a new one."""
        params = definition(self.options, shape, secrets, run_id)
        family = params["family"]
        key = f"{family} {json.dumps(secret_list(secrets or {}))}"
        with self._lock:
            if key in self._arns:
                return self._arns[key]
            try:
                found = self.api.call("ecs", "describe_task_definition", taskDefinition=family)
                existing = found["taskDefinition"]
                same = existing["containerDefinitions"][0].get("secrets", []) == \
                    params["containerDefinitions"][0].get("secrets", [])
                arn = existing["taskDefinitionArn"] \
                    if existing.get("status") == "ACTIVE" and same else None
            except ClientError as exc:
                if not missing(exc):
                    raise LaunchError(describe_failure(family, exc)) from exc
                arn = None       # no such family yet
            if arn is None:
                made = self.api.call("ecs", "register_task_definition", **params)
                arn = made["taskDefinition"]["taskDefinitionArn"]
                self.registered += 1
            self._arns[key] = str(arn)
            return str(arn)
