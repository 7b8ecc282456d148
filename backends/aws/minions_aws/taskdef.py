"""Task definitions: one per role, image and size, registered once and reused.

The family name carries the role, the size and a digest of the whole
definition, so an existing family is always the definition wanted (no
re-registration, no drift), and `find` can read a task's role and
size from its task definition ARN even after StopTask dropped its tags.
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
from dataclasses import dataclass
from typing import Any

from minions.backend import platform_environment
from minions_aws.api import AwsApi, ClientError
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


def definition(options: AwsOptions, shape: TaskShape) -> dict[str, Any]:
    """The RegisterTaskDefinition parameters for `shape` (family included)."""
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
    return {"family": family, **body,
            "tags": [{"key": "minions:role", "value": shape.role}]}


class TaskDefinitions:
    """Registered task definitions of this backend, by family."""

    def __init__(self, api: AwsApi, options: AwsOptions) -> None:
        self.api = api
        self.options = options
        self._arns: dict[str, str] = {}
        self._lock = threading.Lock()
        self.registered = 0
        """How many this backend registered (the rest existed already)."""

    def arn(self, shape: TaskShape) -> str:
        params = definition(self.options, shape)
        family = params["family"]
        with self._lock:
            if family in self._arns:
                return self._arns[family]
            try:
                found = self.api.call("ecs", "describe_task_definition", taskDefinition=family)
                existing = found["taskDefinition"]
                arn = existing["taskDefinitionArn"] if existing.get("status") == "ACTIVE" \
                    else None
            except ClientError:
                arn = None       # no such family yet
            if arn is None:
                made = self.api.call("ecs", "register_task_definition", **params)
                arn = made["taskDefinition"]["taskDefinitionArn"]
                self.registered += 1
            self._arns[family] = str(arn)
            return str(arn)
