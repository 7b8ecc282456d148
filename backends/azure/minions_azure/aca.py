"""The GPU learner: a Container App with TCP ingress on a serverless GPU workload profile.

ACI's GPU support was retired on 2025-07-14, so a GPU learner runs on Container
Apps. A Container Apps *job* has no ingress and ARM reports no address for its
execution, so the learner is a Container App instead (Microsoft.App/containerApps):
one app per learner instance, created by `place` with exactly one replica
(minReplicas = maxReplicas = 1: it runs from create to delete, as a container
group does) and deleted by `stop`. One app per instance, rather than one
long-lived app scaled 0..1 around each Learn, because then an instance is one
tagged resource like every other one: `find` lists it by its tags, `stop` and
`minions gc` delete it, the ledger bills it from create to delete, and no
replica lingers in an app the driver no longer knows about.

The app's ingress is external TCP (`transport = "tcp"`, `targetPort` the
runtime's port, `exposedPort` backend.azure.learner_exposed_port): TCP keeps
the run's TLS end to end (the driver pins the run's certificate) and passes
gRPC's HTTP/2 untouched. The driver reaches the learner at the FQDN ARM reports
(`properties.configuration.ingress.fqdn`, else `properties.latestRevisionFqdn`)
and the exposed port; nothing is configured by hand. TCP ingress needs an
environment with a custom VNet, and an *internal* environment's FQDN resolves
only inside the VNet, through a private DNS zone for its default domain
(https://learn.microsoft.com/en-us/azure/container-apps/ingress-overview#tcp,
https://learn.microsoft.com/en-us/azure/container-apps/networking).

Secrets are app secrets referenced by the container's variables (`secretRef`),
the Container Apps way of keeping them out of the template.
"""

from __future__ import annotations

import re
from dataclasses import replace

from azure.mgmt.appcontainers import models as aca

from minions.backend import InstanceState, LaunchSpec, Resources
from minions.errors import ConfigError
from minions_azure.aci import CONTAINER, runtime_environment, tags
from minions_azure.config import AzureOptions

NAME_LIMIT = 32
"""A Container App's name: 2-32 lowercase letters, digits and dashes
(https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/resource-name-rules#microsoftapp)."""
REVISION_FAILED = {"failed", "degraded"}
"""Revision running states (models._enums.RevisionRunningState) that mean the learner crashed
or cannot start."""


GB_PER_GIB = 2**30 / 1e9
"""Container Apps sizes memory in GiB ("2.0Gi"); minions asks and bills in GB."""
CONSUMPTION_PROFILE = "Consumption"
SIZES_DOC = "https://learn.microsoft.com/en-us/azure/container-apps/containers#allocations"
CONSUMPTION_SIZES: tuple[tuple[float, float], ...] = tuple(
    (0.25 * i, 0.5 * i) for i in range(1, 17))
"""(vCPUs, GiB) a container app on the Consumption profile may ask for, in all: 0.25 vCPU
with 0.5Gi, 0.5 with 1.0Gi, ... 4.0 with 8.0Gi ("Containers in Azure Container Apps",
Allocations, SIZES_DOC: the CPU total must be one of these and the memory the one beside it;
ARM refuses any other pair with ContainerAppInvalidResourceTotal)."""
GPU_PROFILE_SIZES: dict[str, tuple[tuple[float, float], ...]] = {
    # a replica on a serverless GPU profile gets the whole GPU and its VM's CPU and memory
    # (https://learn.microsoft.com/en-us/azure/container-apps/workload-profiles-overview#profile-types,
    # https://learn.microsoft.com/en-us/azure/container-apps/gpu-serverless-overview)
    "Consumption-GPU-NC8as-T4": ((8.0, 56.0),),
    "Consumption-GPU-NC24-A100": ((24.0, 220.0),),
}
"""(vCPUs, GiB) an app on each serverless GPU workload profile type may ask for."""


def profile_sizes(profile_type: str) -> tuple[tuple[float, float], ...]:
    """The (vCPUs, GiB) pairs a workload profile type takes (SIZES_DOC)."""
    return GPU_PROFILE_SIZES.get(profile_type, CONSUMPTION_SIZES)


def describe_pairs(pairs: tuple[tuple[float, float], ...]) -> str:
    return ", ".join(f"{cpu:g} vCPU with {gib:.1f}Gi" for cpu, gib in pairs)


def profile_of(resources: Resources, options: AzureOptions) -> tuple[str, str]:
    """(workload profile name, its type) a learner of `resources` runs on: the GPU profile
    when it asks for a GPU, else the environment's Consumption profile."""
    if resources.gpus:
        return options.gpu_profile_name, options.gpu_workload_profile_type
    return CONSUMPTION_PROFILE, CONSUMPTION_PROFILE


def aca_size(resources: Resources, options: AzureOptions, field: str = "resources",
             round_up: bool | None = None) -> tuple[Resources, str]:
    """(the size a learner app runs and is billed at, in GB; its memory as ARM takes it,
    "<GiB>Gi"): the listed pair asked for, or the smallest one that holds it with
    sizing = round_up; else ConfigError listing the pairs (SIZES_DOC)."""
    round_up = options.sizing == "round_up" if round_up is None else round_up
    _, profile = profile_of(resources, options)
    pairs = profile_sizes(profile)
    asked_gib = resources.memory_gb / GB_PER_GIB
    valid = f"valid sizes on {profile}: {describe_pairs(pairs)} ({SIZES_DOC})"
    fits = [(cpu, gib) for cpu, gib in pairs
            if cpu >= resources.vcpus - 1e-9 and gib >= asked_gib - 1e-3]
    asked = (f"{resources.vcpus:g} vCPU with {resources.memory_gb:g} GB "
             f"({asked_gib:.3g} GiB)")
    if not fits:
        raise ConfigError(field, f"{asked} is larger than a Container App on {profile} "
                          "takes", f"ask for less; {valid}")
    cpu, gib = fits[0]
    sized = replace(resources, vcpus=cpu, memory_gb=round(gib * GB_PER_GIB, 3))
    exact = abs(cpu - resources.vcpus) < 1e-9 and abs(gib - asked_gib) < 1e-3
    if exact or round_up:
        return sized, f"{gib:g}Gi"
    raise ConfigError(field, f"{asked} is not a Container Apps size; the next size up is "
                      f"{cpu:g} vCPU with {gib:.1f}Gi ({sized.memory_gb:g} GB) (or set "
                      'backend.azure.sizing = "round_up")', valid)


def secret_name(variable: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", variable.lower()).strip("-")


def container_app(spec: LaunchSpec, name: str, options: AzureOptions,
                  requested_at: float) -> aca.ContainerApp:
    """The learner's app: one replica, external TCP ingress, secrets as app secrets."""
    env = [aca.EnvironmentVar(name=k, value=v)
           for k, v in runtime_environment(spec, name, options.port).items()]
    env += [aca.EnvironmentVar(name=k, secret_ref=secret_name(k)) for k in spec.secrets]
    secrets = [aca.Secret(name=secret_name(k), value=v) for k, v in spec.secrets.items()]
    # as sized by aca_size: a listed pair, its memory in GiB (the spec's is in GB)
    _, memory_gi = aca_size(spec.resources, options, round_up=True)
    profile_name, _ = profile_of(spec.resources, options)
    registries = None
    identity = None
    if options.registry_identity:
        registries = [aca.RegistryCredentials(server=options.registry_server,
                                              identity=options.registry_identity)]
        identity = aca.ManagedServiceIdentity(
            type="UserAssigned",
            user_assigned_identities={options.registry_identity: aca.UserAssignedIdentity()})
    # models.Ingress: exposed_port is "Exposed Port in containers for TCP traffic from ingress"
    ingress = aca.Ingress(external=True, transport="tcp", target_port=options.port,
                          exposed_port=options.learner_exposed_port)
    return aca.ContainerApp(
        location=options.region, tags=tags(spec, requested_at), identity=identity,
        properties=aca.ContainerAppProperties(
            environment_id=options.containerapps_environment_id,
            workload_profile_name=profile_name,
            configuration=aca.Configuration(
                active_revisions_mode="Single", ingress=ingress, secrets=secrets,
                registries=registries),
            template=aca.Template(
                containers=[aca.Container(
                    name=CONTAINER, image=spec.image or options.gpu_image or options.image,
                    env=env,
                    resources=aca.ContainerResources(cpu=spec.resources.vcpus,
                                                     memory=memory_gi))],
                scale=aca.Scale(min_replicas=1, max_replicas=1)),
        ),
    )


def app_address(app: aca.ContainerApp) -> str | None:
    """fqdn:exposedPort from what ARM returned; None while it has no FQDN yet."""
    props = app.properties
    ingress = props.configuration.ingress if props and props.configuration else None
    fqdn = (ingress.fqdn if ingress else None) or (props.latest_revision_fqdn if props else None)
    port = (ingress.exposed_port or ingress.target_port) if ingress else None
    if not fqdn or not port:
        return None
    return f"{fqdn}:{port}"


def app_state(app: aca.ContainerApp, revision: aca.Revision | None = None
              ) -> tuple[InstanceState, str]:
    """The platform's view of a learner app (and of its latest revision, when read)."""
    props = app.properties
    provisioning = _text(props.provisioning_state if props else None)
    running = _text(props.running_status if props else None)
    if provisioning == "failed":
        return InstanceState.FAILED, f"provisioning failed{_revision_detail(revision)}"
    if provisioning in ("canceled", "deleting"):
        return InstanceState.STOPPED, f"the app is {provisioning}"
    rev = revision.properties if revision is not None else None
    rev_state = _text(rev.running_state if rev else None)
    if rev_state in REVISION_FAILED:
        return InstanceState.FAILED, f"its revision is {rev_state}{_revision_detail(revision)}"
    if running in ("stopped", "suspended"):
        return InstanceState.STOPPED, f"the app is {running}"
    ready = bool(props and props.latest_revision_name
                 and props.latest_ready_revision_name == props.latest_revision_name)
    if provisioning == "succeeded" and running == "running" and ready \
            and app_address(app) is not None:
        return InstanceState.RUNNING, ""
    return InstanceState.PENDING, (f"the app is {provisioning or 'being created'}"
                                   f"{', ' + running if running else ''}"
                                   f"{', its revision ' + rev_state if rev_state else ''}")


def _text(value: object) -> str:
    """A state as ARM spells it, lowercased (the SDK gives enums for known values)."""
    return str(getattr(value, "value", value) or "").lower()


def _revision_detail(revision: aca.Revision | None) -> str:
    rev = revision.properties if revision is not None else None
    if rev is None:
        return ""
    health = f"health {_text(rev.health_state)}" if rev.health_state else ""
    text = "; ".join(str(x) for x in (rev.provisioning_error, health) if x)
    return f" ({text})" if text else ""
