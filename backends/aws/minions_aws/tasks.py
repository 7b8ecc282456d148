"""Reading ECS task descriptions: state, address, why a task stopped.

Pure functions over the dicts DescribeTasks returns, so every rule here is
the same for AWS and for the emulator.
"""

from __future__ import annotations

from typing import Any

from minions.backend import InstanceState

STARTING = frozenset({"PROVISIONING", "PENDING", "ACTIVATING"})
SPOT_INTERRUPTION = "SpotInterruption"
SPOT_REASON = "Your Spot Task was interrupted"
FAILED_TO_START = "TaskFailedToStart"
STOPPED_BY_US = "minions: terminated"
"""The reason StopTask records for our own stops."""


PULL_FAILURES = ("CannotPullContainerError", "ResourceInitializationError")
"""How ECS's reasons start when a task could not pull its image, or its registry auth,
secrets or log setup, before its container started
(https://docs.aws.amazon.com/AmazonECS/latest/developerguide/stopped-task-error-codes.html)."""
NO_PUBLIC_IP = (
    "the task has no public IP (backend.aws.assign_public_ip = false), so it reaches ECR, "
    "S3 and CloudWatch Logs only through its subnets' NAT gateway or VPC endpoints; without "
    "them it cannot pull its image. Fix: deploy infra/aws/minions.yaml with "
    "PrivateSubnets=nat or PrivateSubnets=endpoints and use its PrivateSubnets output, or set "
    "assign_public_ip = true (`minions doctor --backend aws` checks the subnets' routes)")

STILL_PENDING = (
    "it has no public IP (assign_public_ip = false): if it never starts, its subnets may "
    "lack the NAT gateway or VPC endpoints (ECR, S3, CloudWatch Logs) it pulls its image "
    "through; `minions doctor --backend aws` checks their routes")


def pull_failed(task: dict[str, Any]) -> bool:
    """True when the task stopped because it could not pull its image (or registry auth)."""
    reasons = [str(task.get("stoppedReason") or "")] + [
        str(c.get("reason") or "") for c in task.get("containers") or []]
    return any(r.startswith(PULL_FAILURES) or f" {PULL_FAILURES[0]}" in r for r in reasons)


def task_id(task_arn: str) -> str:
    return task_arn.rsplit("/", 1)[-1]


def family_of(task: dict[str, Any]) -> str:
    """The task definition family: arn:...:task-definition/FAMILY:REVISION -> FAMILY."""
    arn = str(task.get("taskDefinitionArn", ""))
    return arn.rsplit("/", 1)[-1].rsplit(":", 1)[0]


def tag(task: dict[str, Any], key: str) -> str | None:
    for item in task.get("tags") or []:
        if item.get("key") == key:
            return str(item.get("value"))
    return None


def interrupted(task: dict[str, Any]) -> bool:
    """True when Fargate Spot took the task back (the 2-minute notice, then SIGTERM)."""
    return task.get("stopCode") == SPOT_INTERRUPTION or \
        SPOT_REASON in str(task.get("stoppedReason", ""))


def state_of(task: dict[str, Any]) -> InstanceState:
    """The instance state of a described task.

    A task that is stopping is STOPPED (it serves nothing more). It is
    FAILED when the platform ended it: a Spot interruption, a task that
    failed to start, or a container that exited with an error; a task we
    stopped, or whose runtime exited cleanly (its idle or lifetime limit),
    is STOPPED.
    """
    last = str(task.get("lastStatus", ""))
    desired = str(task.get("desiredStatus", ""))
    if last in STARTING and desired != "STOPPED":
        return InstanceState.PENDING
    if last == "RUNNING" and desired != "STOPPED":
        return InstanceState.RUNNING
    if interrupted(task) or task.get("stopCode") == FAILED_TO_START:
        return InstanceState.FAILED
    if task.get("stoppedReason") == STOPPED_BY_US or task.get("stopCode") == "UserInitiated":
        return InstanceState.STOPPED
    codes = [c.get("exitCode") for c in task.get("containers") or []]
    if any(code not in (None, 0) for code in codes):
        return InstanceState.FAILED
    return InstanceState.STOPPED


def stop_description(task: dict[str, Any]) -> str:
    """Why a task stopped, in ECS's words: stop code, reason, container exit codes."""
    parts = []
    if task.get("stopCode"):
        parts.append(str(task["stopCode"]))
    if task.get("stoppedReason"):
        parts.append(str(task["stoppedReason"]))
    for container in task.get("containers") or []:
        if container.get("reason"):
            parts.append(f"{container.get('name')}: {container['reason']}")
        if container.get("exitCode") not in (None, 0) or container.get("lastStatus") == "STOPPED":
            parts.append(f"{container.get('name')} exit code {container.get('exitCode')}")
    return "; ".join(parts) or f"last status {task.get('lastStatus')}"


def eni_detail(task: dict[str, Any], name: str) -> str | None:
    """A detail of the task's network interface (privateIPv4Address, networkInterfaceId)."""
    for attachment in task.get("attachments") or []:
        if attachment.get("type") != "ElasticNetworkInterface":
            continue
        for detail in attachment.get("details") or []:
            if detail.get("name") == name and detail.get("value"):
                return str(detail["value"])
    return None
