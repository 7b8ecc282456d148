"""The AWS backend's options: `[backend.aws]` in the run's TOML, or environment.

Every field can also come from `MINIONS_AWS_<FIELD>` (for example
`MINIONS_AWS_CLUSTER`, `MINIONS_AWS_SUBNETS=subnet-a,subnet-b`); a value in
the TOML table wins over the environment. `minions gc` builds the backend
without a config file, so the environment is how it finds the cluster.
The region also comes from `AWS_REGION` / `AWS_DEFAULT_REGION`, and boto3
reads `AWS_ENDPOINT_URL` itself. Credentials come from boto3's default chain
(environment, shared config and SSO, instance or task role).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from minions.backend import PriceSheet
from minions.config import plugin_options
from minions.errors import ConfigError
from minions_aws import prices

SECTION = "backend.aws"
ENV_PREFIX = "MINIONS_AWS_"
CAPACITIES = ("FARGATE", "FARGATE_SPOT")
ARCHITECTURES = ("X86_64", "ARM64")
LEARNERS = ("fargate", "gpu")
SIZINGS = ("exact", "round_up")
FARGATE_VCPU_QUOTA = "L-3032A538"
"""Service Quotas code of 'Fargate On-Demand vCPU resource count'."""
FARGATE_SPOT_VCPU_QUOTA = "L-36FBB829"
"""Service Quotas code of 'Fargate Spot vCPU resource count'."""
_ARN = re.compile(r"^arn:aws[a-z-]*:iam::\d{12}:role/.+$")


@dataclass(frozen=True)
class AwsOptions:
    region: str = "us-east-1"
    """AWS region of the cluster (also AWS_REGION)."""
    cluster: str = "minions"
    """ECS cluster with the FARGATE and FARGATE_SPOT capacity providers (infra/aws stack)."""
    subnets: tuple[str, ...] = ()
    """Subnets of the tasks' network interfaces (awsvpc)."""
    security_group: str = ""
    """Security group of the tasks: opens only the gRPC port to the driver."""
    assign_public_ip: bool = True
    """Give each task a public IP and call it there (the driver runs outside the VPC).
    False: call the task's private IP (the driver runs inside the VPC)."""
    image: str = ""
    """The function image (infra/image/Dockerfile), for example
    ACCOUNT.dkr.ecr.REGION.amazonaws.com/minions:TAG."""
    learner_image: str = ""
    """The learner's image when it differs (infra/image/Dockerfile.cuda for learner = "gpu");
    "" uses `image`."""
    task_role_arn: str = ""
    """IAM role the functions run as (they need no AWS permissions)."""
    execution_role_arn: str = ""
    """IAM role ECS uses to pull the image and write logs."""
    capacity: str = "FARGATE"
    """Actors' capacity: FARGATE (on-demand) or FARGATE_SPOT (x86_64 only)."""
    cpu_architecture: str = "X86_64"
    """X86_64 or ARM64 (the image must be built for it)."""
    sizing: str = "exact"
    """exact: a function's vCPUs and memory must be a Fargate size (else a clear error);
    round_up: run it at the smallest Fargate size that covers it, billed at that size (the
    budget's worst case is computed from the size asked for, so it then counts a little low)."""
    learner: str = "fargate"
    """Where the learner runs: fargate (CPU) or gpu (an ECS capacity provider of GPU instances)."""
    gpu_capacity_provider: str = ""
    """The cluster's capacity provider of GPU instances (learner = "gpu")."""
    log_group: str = "/minions/minions/functions"
    """CloudWatch log group of the functions' output ("" sends no logs). The default is the
    log group of infra/aws/minions.yaml deployed as stack "minions" (the cluster's default
    too): `/minions/${AWS::StackName}/functions`, the stack output LogGroup."""
    port: int = 50051
    """Port the runtime listens on in the task."""
    vcpu_quota: int = 6
    """Fargate vCPUs the account may run at once when Service Quotas cannot be read
    (the default of L-3032A538 / L-36FBB829; raise it to your account's value)."""
    endpoint_url: str | None = None
    """Send every AWS call here (an emulator in tests); None: AWS itself."""
    address_dir: str | None = None
    """Data-plane hook: read a task's address (`host:port`) from the file named by its task
    id in this folder instead of its network interface. For tunnels and emulators whose
    tasks are not reachable at their IPs; None in a real account."""
    poll_interval_s: float = 1.0
    """Seconds at least between two DescribeTasks rounds: every `observe` made at once
    shares one round, 100 tasks a call (watch.py)."""
    run_task_rate: float = 20.0
    """RunTask calls per second at most (ECS allows 20)."""
    launch_rate: float = 20.0
    """Tasks launched per second at most, sustained (Fargate's token bucket refills at 20)."""
    launch_burst: int = 100
    """Tasks launched at once at most (Fargate's token bucket holds 100)."""
    api_attempts: int = 8
    """Attempts of an AWS call that is throttled or fails transiently."""
    api_backoff_s: float = 0.5
    """First wait before retrying a throttled call (doubles, with jitter, up to 20 s)."""
    family_prefix: str = "minions"
    """Prefix of the task definition families (and how gc recognises our tasks)."""

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any],
                     env: Mapping[str, str] | None = None) -> AwsOptions:
        options = plugin_options(cls, SECTION, raw, os.environ if env is None else env,
                                  ENV_PREFIX, {"region": ("AWS_REGION", "AWS_DEFAULT_REGION")})
        options.check()
        return options

    def check(self) -> None:
        """Problems that make every launch fail, raised when the backend is built."""
        def bad(name: str, problem: str, fix: str = "") -> ConfigError:
            return ConfigError(f"{SECTION}.{name}", problem, fix)

        if self.capacity not in CAPACITIES:
            raise bad("capacity", f"{self.capacity!r} is not one of {', '.join(CAPACITIES)}")
        if self.cpu_architecture not in ARCHITECTURES:
            raise bad("cpu_architecture",
                      f"{self.cpu_architecture!r} is not one of {', '.join(ARCHITECTURES)}")
        if self.capacity == "FARGATE_SPOT" and self.cpu_architecture != "X86_64":
            raise bad("capacity", "FARGATE_SPOT runs x86_64 tasks only, not ARM64",
                      'use capacity = "FARGATE" for ARM64, or cpu_architecture = "X86_64"')
        if self.sizing not in SIZINGS:
            raise bad("sizing", f"{self.sizing!r} is not one of {', '.join(SIZINGS)}")
        if self.learner not in LEARNERS:
            raise bad("learner", f"{self.learner!r} is not one of {', '.join(LEARNERS)}")
        if self.learner == "gpu" and not self.gpu_capacity_provider:
            raise bad("gpu_capacity_provider", 'is required when learner = "gpu"',
                      "name the cluster's capacity provider of GPU instances "
                      "(the stack output GpuCapacityProvider)")
        for name in ("task_role_arn", "execution_role_arn"):
            value = getattr(self, name)
            if value and not _ARN.match(value):
                raise bad(name, f"{value!r} is not an IAM role ARN",
                          "give arn:aws:iam::ACCOUNT:role/NAME (the stack outputs)")
        if not 0 < self.port < 65536:
            raise bad("port", f"{self.port} is not a TCP port")
        positive = ("poll_interval_s", "run_task_rate", "launch_rate", "api_backoff_s")
        for name in positive:
            if getattr(self, name) <= 0:
                raise bad(name, f"{getattr(self, name)!r} must be > 0")
        for name in ("launch_burst", "api_attempts", "vcpu_quota"):
            if getattr(self, name) < 1:
                raise bad(name, f"{getattr(self, name)!r} must be >= 1")
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", self.family_prefix):
            raise bad("family_prefix", f"{self.family_prefix!r} must be 1-64 letters, "
                      "digits, - or _")

    def missing_for_launch(self) -> list[tuple[str, str]]:
        """Options a launch needs that are empty: (name, what to set)."""
        needs = [("image", "the function image pushed to ECR (infra/aws/README.md, step 3)"),
                 ("subnets", "the stack output Subnets, comma-separated"),
                 ("security_group", "the stack output SecurityGroup"),
                 ("execution_role_arn", "the stack output ExecutionRoleArn")]
        return [(name, fix) for name, fix in needs if not getattr(self, name)]

    def price_sheet(self, spot: bool = False) -> PriceSheet:
        """The Fargate sheet: on-demand rates (the learner, and the run's default), or
        Spot rates for actors on FARGATE_SPOT (`spot=True`). The core applies
        `[backend.aws.prices]` over it (minions/backend_tables.py)."""
        return prices.fargate_sheet(self.cpu_architecture, spot=spot)
