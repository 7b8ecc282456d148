"""Container groups: one per function instance, built from a LaunchSpec, read back to states.

Names: `mn-<run>-<role letter>-<random>`, within ARM's rule for container
groups (NAME_RULES_DOC: 1-63 lowercase letters, digits and hyphens, starting
and ending alphanumeric, no two hyphens in a row); the run id, role and
expiry travel as tags (values capped at ARM's 256 characters, TAG_DOC),
which is how `find` finds a run's groups after a driver crash.

Sizes (ACI_SIZE_DOC): one Linux container group takes at most 4 vCPU and
16 GB by default (the "Resource availability by region" table; some regions
allow more, hence `max_group_vcpus` / `max_group_memory_gb`), CPU and memory
each to one decimal place (`az container create --cpu / --memory`: "accurate
to one decimal place"; the SDK's ResourceRequests only says float).
"""

from __future__ import annotations

import hashlib
import math
import re
import uuid
from collections.abc import Mapping
from typing import Any

from azure.mgmt.containerinstance import models as aci

from minions.backend import InstanceState, LaunchSpec, Resources, platform_environment
from minions.errors import ConfigError
from minions_azure.config import AzureOptions

NAME_RULES_DOC = ("https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/"
                  "resource-name-rules#microsoftcontainerinstance")
TAG_DOC = ("https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/"
           "tag-resources#limitations")
ACI_SIZE_DOC = ("https://learn.microsoft.com/en-us/azure/container-instances/"
                "container-instances-region-availability")
GROUP_NAME = re.compile(r"^(?=.{1,63}$)[a-z0-9]+(-[a-z0-9]+)*$")
"""ARM's rule for Microsoft.ContainerInstance/containerGroups names (NAME_RULES_DOC)."""
TAG_VALUE_MAX = 256
"""ARM: a tag value has at most 256 characters (a tag name 512; TAG_DOC)."""
SIZE_STEP = 0.1
"""ACI takes CPU and memory (GB) to one decimal place."""

CONTAINER = "runtime"
TAG_RUN, TAG_ROLE, TAG_EXPIRES, TAG_VCPUS, TAG_MEMORY, TAG_GPUS, TAG_GPU_TYPE, TAG_REQUESTED = (
    "minions-run", "minions-role", "minions-expires-at", "minions-vcpus", "minions-memory-gb",
    "minions-gpus", "minions-gpu-type", "minions-requested-at")


def group_name(run_id: str, role: str) -> str:
    """`mn-<run>-<role letter>-<random>`: a valid container group name for any run id
    (runs of other characters become one hyphen; the cut run part ends alphanumeric)."""
    run = re.sub(r"[^a-z0-9]+", "-", run_id.lower()).strip("-")[:36].rstrip("-") or "run"
    letter = (re.sub(r"[^a-z0-9]", "", role.lower()) or "x")[0]
    return f"mn-{run}-{letter}-{uuid.uuid4().hex[:10]}"


def tag_value(value: str) -> str:
    """`value` as an ARM tag value: itself up to 256 characters, else its head and a hash
    of the whole (so two long run ids still get different tags)."""
    if len(value) <= TAG_VALUE_MAX:
        return value
    digest = hashlib.sha256(value.encode()).hexdigest()[:16]
    return f"{value[:TAG_VALUE_MAX - 17]}~{digest}"


def _steps(value: float) -> int:
    """`value` in 0.1 steps, rounded up (1.33 -> 14); exact values stay exact (1.4 -> 14)."""
    return math.ceil(round(value / SIZE_STEP, 6))


def describe_sizes(options: AzureOptions) -> str:
    return (f"{SIZE_STEP:g}-{options.max_group_vcpus:g} vCPU and {SIZE_STEP:g}-"
            f"{options.max_group_memory_gb:g} GB, each in {SIZE_STEP:g} steps, per Linux "
            f"container group in {options.region} ({ACI_SIZE_DOC})")


def aci_size(resources: Resources, options: AzureOptions, field: str = "resources",
             round_up: bool | None = None) -> Resources:
    """The size ACI runs `resources` at: as asked when it is a valid size, the next size up
    with sizing = round_up; else ConfigError naming the valid sizes."""
    round_up = options.sizing == "round_up" if round_up is None else round_up
    cpu, memory = max(1, _steps(resources.vcpus)), max(1, _steps(resources.memory_gb))
    sized = Resources(round(cpu * SIZE_STEP, 1), round(memory * SIZE_STEP, 1), resources.gpus,
                      resources.gpu_type)
    valid = f"valid sizes: {describe_sizes(options)}"
    if resources.gpus:
        raise ConfigError(field, f"asks for {resources.gpus} GPU, and ACI has no GPUs "
                          "(retired 2025-07-14)", 'set backend.azure.learner_kind = '
                          '"containerapps" for a GPU learner, or ask for 0 GPUs')
    if sized.vcpus > options.max_group_vcpus + 1e-9 \
            or sized.memory_gb > options.max_group_memory_gb + 1e-9:
        raise ConfigError(field, f"{resources.vcpus:g} vCPU with {resources.memory_gb:g} GB "
                          "is larger than one ACI container group", f"ask for less; {valid} "
                          "(raise backend.azure.max_group_vcpus / max_group_memory_gb only "
                          "where the region allows more)")
    exact = (abs(sized.vcpus - resources.vcpus) < 1e-6
             and abs(sized.memory_gb - resources.memory_gb) < 1e-6)
    if exact or round_up:
        return sized
    raise ConfigError(field, f"{resources.vcpus:g} vCPU with {resources.memory_gb:g} GB is not "
                      f"an ACI size; the next size up is {sized.vcpus:g} vCPU with "
                      f"{sized.memory_gb:g} GB (or set backend.azure.sizing = \"round_up\")",
                      valid)


def runtime_environment(spec: LaunchSpec, name: str, port: int) -> dict[str, str]:
    """The runtime's plain settings: the spec's, unchanged, plus what the platform decides
    (it listens on every interface of the container, at `port`, named `name`)."""
    return {**spec.environment, **platform_environment("0.0.0.0", port, name)}


def tags(spec: LaunchSpec, requested_at: float) -> dict[str, str]:
    out = {TAG_RUN: tag_value(spec.run_id), TAG_ROLE: tag_value(spec.role),
           TAG_EXPIRES: f"{spec.expires_at:.0f}",
           TAG_VCPUS: f"{spec.resources.vcpus:g}", TAG_MEMORY: f"{spec.resources.memory_gb:g}",
           TAG_GPUS: str(spec.resources.gpus), TAG_REQUESTED: f"{requested_at:.3f}"}
    if spec.resources.gpu_type:
        out[TAG_GPU_TYPE] = tag_value(spec.resources.gpu_type)
    return out


def resources_from_tags(tag_map: Mapping[str, str]) -> Resources:
    return Resources(float(tag_map.get(TAG_VCPUS, 1)), float(tag_map.get(TAG_MEMORY, 1)),
                     int(tag_map.get(TAG_GPUS, 0)), tag_map.get(TAG_GPU_TYPE) or None)


def number_tag(tag_map: Mapping[str, str], key: str) -> float | None:
    """A tag's number; None when it is missing or someone wrote something else there."""
    try:
        return float(tag_map[key])
    except (KeyError, ValueError):
        return None


def container_group(spec: LaunchSpec, name: str, options: AzureOptions,
                    requested_at: float, command: list[str] | None = None) -> aci.ContainerGroup:
    """The group's model: restart policy Never, secrets only as secure variables."""
    env = [aci.EnvironmentVariable(name=k, value=v)
           for k, v in runtime_environment(spec, name, options.port).items()]
    env += [aci.EnvironmentVariable(name=k, secure_value=v) for k, v in spec.secrets.items()]
    container = aci.Container(
        name=CONTAINER, image=spec.image or options.image, command=command,
        ports=[aci.ContainerPort(port=options.port, protocol="TCP")],
        environment_variables=env,
        resources=aci.ResourceRequirements(requests=aci.ResourceRequests(
            cpu=spec.resources.vcpus, memory_in_gb=spec.resources.memory_gb)),
    )
    group: dict[str, Any] = {}
    if options.subnet_id:
        group["subnet_ids"] = [aci.ContainerGroupSubnetId(id=options.subnet_id)]
        group["ip_address"] = aci.IpAddress(type="Private", ports=[aci.Port(
            port=options.port, protocol="TCP")])
    else:
        group["ip_address"] = aci.IpAddress(type="Public", ports=[aci.Port(
            port=options.port, protocol="TCP")])
    if options.registry_identity:
        group["identity"] = aci.ContainerGroupIdentity(
            type="UserAssigned",
            user_assigned_identities={options.registry_identity: aci.UserAssignedIdentities()})
        group["image_registry_credentials"] = [aci.ImageRegistryCredential(
            server=options.registry_server, identity=options.registry_identity)]
    elif options.registry_username:
        group["image_registry_credentials"] = [aci.ImageRegistryCredential(
            server=options.registry_server, username=options.registry_username,
            password=options.registry_password)]
    return aci.ContainerGroup(
        location=options.region, os_type="Linux", restart_policy="Never",
        containers=[container], tags=tags(spec, requested_at), **group)


def group_state(group: aci.ContainerGroup) -> tuple[InstanceState, str]:
    """The platform's view of a group, and a reason when it is not serving."""
    provisioning = (group.provisioning_state or "").lower()
    if provisioning == "failed":
        return InstanceState.FAILED, f"provisioning failed{_events(group)}"
    view = group.instance_view
    state = (view.state if view else "") or ""
    container = group.containers[0] if group.containers else None
    current = (container.instance_view.current_state
               if container is not None and container.instance_view else None)
    if current is not None and (current.state or "").lower() == "terminated":
        return InstanceState.STOPPED, (f"its container exited with code {current.exit_code} "
                                       f"({current.detail_status or 'no detail'})")
    if state.lower() in ("succeeded", "stopped"):
        return InstanceState.STOPPED, f"the group is {state}"
    if state.lower() == "failed":
        return InstanceState.FAILED, f"the group failed{_events(group)}"
    if state.lower() == "running" and current is not None \
            and (current.state or "").lower() == "running":
        return InstanceState.RUNNING, ""
    waiting = (f", its container {current.state} ({current.detail_status or 'no detail'})"
               if current is not None and current.state else "")
    return InstanceState.PENDING, f"the group is {state or provisioning or 'pending'}{waiting}"


def group_address(group: aci.ContainerGroup) -> str | None:
    ip = group.ip_address
    if ip is None or not ip.ip or not ip.ports:
        return None
    return f"{ip.ip}:{ip.ports[0].port}"


def _events(group: aci.ContainerGroup) -> str:
    container = group.containers[0] if group.containers else None
    events: list[aci.Event] = ((container.instance_view.events or [])
                               if container and container.instance_view else [])
    text = "; ".join(f"{e.name}: {e.message}" for e in events[-3:] if e.message)
    return f" ({text})" if text else ""
