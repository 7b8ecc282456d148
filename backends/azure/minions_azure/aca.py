"""The GPU learner: a Container Apps job on a serverless GPU workload profile.

ACI's GPU support was retired on 2025-07-14, so a GPU learner runs as one
manually triggered Container Apps job per instance (one replica, no retries)
in an environment with a GPU workload profile. The job is the tagged
resource `find` finds; its one execution is the running function, started by
the backend once ARM has provisioned the job (backend.py: the first `observe`
that finds it provisioned).
Secrets are job secrets referenced by the container's variables (`secretRef`),
the ACA way of keeping them out of the template.
"""

from __future__ import annotations

import re
from typing import Any

from azure.mgmt.appcontainers import models as aca

from minions.backend import InstanceState, LaunchSpec
from minions_azure.aci import CONTAINER, runtime_environment, tags
from minions_azure.config import AzureOptions

RUNNING = {"running", "processing"}
STOPPED = {"stopped", "succeeded"}
FAILED = {"failed", "degraded"}


def secret_name(variable: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", variable.lower()).strip("-")


def job(spec: LaunchSpec, name: str, options: AzureOptions, requested_at: float,
        lifetime_s: int) -> aca.Job:
    port = int(options.learner_address.rsplit(":", 1)[1])
    env = [aca.EnvironmentVar(name=k, value=v)
           for k, v in runtime_environment(spec, name, port).items()]
    env += [aca.EnvironmentVar(name=k, secret_ref=secret_name(k)) for k in spec.secrets]
    secrets = [aca.Secret(name=secret_name(k), value=v) for k, v in spec.secrets.items()]
    memory_gi = f"{spec.resources.memory_gb:g}Gi"
    configuration: dict[str, Any] = {
        "trigger_type": "Manual", "replica_timeout": lifetime_s, "replica_retry_limit": 0,
        "manual_trigger_config": aca.JobConfigurationManualTriggerConfig(
            parallelism=1, replica_completion_count=1),
        "secrets": secrets,
    }
    identity = None
    if options.registry_identity:
        configuration["registries"] = [aca.RegistryCredentials(
            server=options.registry_server, identity=options.registry_identity)]
        identity = aca.ManagedServiceIdentity(
            type="UserAssigned",
            user_assigned_identities={options.registry_identity: aca.UserAssignedIdentity()})
    return aca.Job(
        location=options.region, tags=tags(spec, requested_at), identity=identity,
        properties=aca.JobProperties(
            environment_id=options.containerapps_environment_id,
            workload_profile_name=options.gpu_profile_name,
            configuration=aca.JobConfiguration(**configuration),
            template=aca.JobTemplate(containers=[aca.Container(
                name=CONTAINER, image=spec.image or options.gpu_image or options.image, env=env,
                resources=aca.ContainerResources(cpu=spec.resources.vcpus, memory=memory_gi))]),
        ),
    )


def latest_execution(executions: list[aca.JobExecution]) -> aca.JobExecution | None:
    """The execution a job's learner runs in: its newest (a job here has one)."""
    def started(execution: aca.JobExecution) -> float:
        when = execution.properties.start_time if execution.properties else None
        return when.timestamp() if when is not None else 0.0
    return max(executions, key=started, default=None)


def execution_state(execution: aca.JobExecution) -> tuple[InstanceState, str]:
    props = execution.properties
    status = ((props.status if props else None) or "").lower()
    if status in RUNNING:
        return InstanceState.RUNNING, ""
    detail = (f" ({props.reason}: {props.message})" if props and (props.reason or props.message)
              else "")
    if status in STOPPED:
        return InstanceState.STOPPED, f"the job execution is {status}{detail}"
    if status in FAILED:
        return InstanceState.FAILED, f"the job execution {status}{detail}"
    return InstanceState.PENDING, f"the job execution is {status or 'starting'}"
