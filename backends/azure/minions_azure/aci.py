"""Container groups: one per function instance, built from a LaunchSpec, read back to states.

Names: `mn-<run>-<role letter>-<random>` (ACI allows 63 lowercase letters,
digits and dashes); the run id, role and expiry travel as tags, which is how
`find` finds a run's groups after a driver crash.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Mapping
from typing import Any

from azure.mgmt.containerinstance import models as aci

from minions.backend import InstanceState, LaunchSpec, Resources, platform_environment
from minions_azure.config import AzureOptions

CONTAINER = "runtime"
TAG_RUN, TAG_ROLE, TAG_EXPIRES, TAG_VCPUS, TAG_MEMORY, TAG_GPUS, TAG_GPU_TYPE, TAG_REQUESTED = (
    "minions-run", "minions-role", "minions-expires-at", "minions-vcpus", "minions-memory-gb",
    "minions-gpus", "minions-gpu-type", "minions-requested-at")


def group_name(run_id: str, role: str) -> str:
    run = re.sub(r"[^a-z0-9]+", "-", run_id.lower()).strip("-")[:36] or "run"
    return f"mn-{run}-{role[0]}-{uuid.uuid4().hex[:10]}"


def runtime_environment(spec: LaunchSpec, name: str, port: int) -> dict[str, str]:
    """The runtime's plain settings: the spec's, unchanged, plus what the platform decides
    (it listens on every interface of the container, at `port`, named `name`)."""
    return {**spec.environment, **platform_environment("0.0.0.0", port, name)}


def tags(spec: LaunchSpec, requested_at: float) -> dict[str, str]:
    out = {TAG_RUN: spec.run_id, TAG_ROLE: spec.role, TAG_EXPIRES: f"{spec.expires_at:.0f}",
           TAG_VCPUS: f"{spec.resources.vcpus:g}", TAG_MEMORY: f"{spec.resources.memory_gb:g}",
           TAG_GPUS: str(spec.resources.gpus), TAG_REQUESTED: f"{requested_at:.3f}"}
    if spec.resources.gpu_type:
        out[TAG_GPU_TYPE] = spec.resources.gpu_type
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
