"""`minions doctor --backend azure`: can a run start here, and if not, what to fix.

Checks, in order: the options name a subscription, group and image; the
credentials give a token; the resource group answers; the region's ACI quota
has room for a round; the image pulls and imports the runtime (a short probe
group, deleted afterwards); for a GPU learner, the Container Apps settings.
"""

from __future__ import annotations

import contextlib
import logging
import re
import time
import uuid
from typing import TYPE_CHECKING

from azure.core.exceptions import AzureError, ClientAuthenticationError

from minions.backend import Check, InstanceState, LaunchSpec, Resources
from minions.errors import MinionsError
from minions_azure import aci
from minions_azure.arm import ARM_SCOPE, make_credential
from minions_azure.config import TARGET_FIELDS
from minions_azure.errors import explain

if TYPE_CHECKING:
    from minions_azure.backend import AzureBackend

PROBE_COMMAND = ["python", "-c", "import minions.runtime.server"]
PROBE_TIMEOUT_S = 300.0


def run_checks(backend: AzureBackend) -> list[Check]:
    options = backend.options
    prices = backend.price_sheet()
    checks = [Check("price sheet", True, f"{prices.name} (as of {prices.as_of})")]
    missing = options.missing()
    # every missing option at once, one line and one fix each (not the first one only)
    checks += [Check(f"option {e.field.rsplit('.', 1)[-1]}", False, e.problem, e.fix)
               for e in missing]
    if not missing:
        checks.append(Check("options", True, f"subscription {options.subscription_id}, "
                            f"group {options.resource_group}, region {options.region}"))
    checks.append(_credential_check(backend))
    if not checks[-1].ok or any(e.field in TARGET_FIELDS for e in missing):
        return checks          # every call to ARM would fail the same way
    client = backend._aci_client()
    try:
        groups = list(client.container_groups.list_by_resource_group(options.resource_group))
        mine = sum(1 for g in groups if (g.tags or {}).get(aci.TAG_RUN))
        checks.append(Check("resource group", True, f"{options.resource_group}: "
                            f"{len(groups)} container groups ({mine} of minions runs)"))
    except AzureError as exc:
        return [*checks, Check("resource group", False, explain(exc, options.resource_group),
                               f"az group create -n {options.resource_group} -l "
                               f"{options.region}, then deploy infra/azure/main.bicep")]
    checks.append(_quota_check(backend))
    if options.doctor_probe and options.image:
        checks.append(_image_check(backend))
    if options.learner_kind == "containerapps" and options.containerapps_environment_id:
        checks.append(Check("GPU learner", True, f"a Container App on {options.gpu_type} "
                            f"(profile {options.gpu_profile_name}) with TCP ingress on port "
                            f"{options.learner_exposed_port}, reached at its FQDN: the "
                            "environment must have a custom VNet (TCP ingress needs one) and "
                            "the driver must resolve and reach it (infra/azure/README.md, 7)"))
    return checks


def _credential_check(backend: AzureBackend) -> Check:
    """One line: a token, or why not (DefaultAzureCredential's own report is a page long,
    and it logs it as a warning too: quieted here, summed up in the line)."""
    options = backend.options
    fix = ("az login (or a managed identity, or AZURE_CLIENT_ID, AZURE_TENANT_ID and "
           "AZURE_CLIENT_SECRET of a service principal)")
    quiet = logging.getLogger("azure.identity")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        make_credential(options).get_token(ARM_SCOPE)
        return Check("credentials", True, "got an ARM token")
    except (ClientAuthenticationError, AzureError, ValueError, OSError) as exc:
        return Check("credentials", False, _credential_summary(str(exc)), fix)
    finally:
        quiet.setLevel(level)


def _credential_summary(text: str) -> str:
    """DefaultAzureCredential's report in one line: how many sources it tried, and what the
    Azure CLI said (the fix is `az login`)."""
    tried = re.findall(r"^\s*(\w+Credential): (.*)$", text, re.MULTILINE)
    if not tried:
        first = (text.strip().splitlines() or ["no detail"])[0]
        return first[:200]
    cli = next((why for name, why in tried if name == "AzureCliCredential"), "")
    cli_part = f"; Azure CLI: {cli.strip().rstrip('.')[:100]}" if cli else ""
    return f"no Azure credential gave a token ({len(tried)} sources tried){cli_part}"


def _quota_check(backend: AzureBackend) -> Check:
    try:
        usage = backend.quota()
    except (AzureError, MinionsError) as exc:
        return Check("quota", False, f"could not read the region's usage: {exc}",
                     "give the credentials Reader on the subscription")
    groups_used, groups_limit = usage.get("ContainerGroups", (0.0, 0.0))
    cores_used, cores_limit = usage.get("StandardCores", (0.0, 0.0))
    detail = (f"{groups_used:g} of {groups_limit:g} container groups and {cores_used:g} of "
              f"{cores_limit:g} vCPUs in use in {backend.options.region}")
    room = backend.max_instances(Resources(1.0, 1.5)) or 0
    if room < 2:
        return Check("quota", False, detail, "delete leftovers (minions gc --backend azure "
                     "--all) or ask for more in Subscriptions > Usage + quotas")
    return Check("quota", True, f"{detail}: room for {room} one-vCPU functions")


def _image_check(backend: AzureBackend) -> Check:
    """Pull the image in a probe group that only imports the runtime, then delete it."""
    options = backend.options
    spec = LaunchSpec(run_id="doctor", role="actor", resources=Resources(1.0, 1.5),
                      environment={}, secrets={}, expires_at=time.time() + PROBE_TIMEOUT_S)
    name = f"mn-doctor-{uuid.uuid4().hex[:10]}"
    group = aci.container_group(spec, name, options, time.time(), command=PROBE_COMMAND)
    group.ip_address = None
    group.containers[0].ports = []
    client = backend._aci_client()
    fix = ("build and push the image (infra/azure/README.md), check backend.azure.image, and "
           "give registry_identity AcrPull on the registry")
    try:
        client.container_groups.begin_create_or_update(options.resource_group, name,
                                                       group).result()
        deadline = time.monotonic() + PROBE_TIMEOUT_S
        while time.monotonic() < deadline:
            state, why = aci.group_state(client.container_groups.get(options.resource_group,
                                                                     name))
            if state in (InstanceState.STOPPED, InstanceState.FAILED):
                ok = "code 0" in why
                return Check("image", ok, f"{options.image}: the probe {why}",
                             "" if ok else fix + f"; the probe's log: {backend._logs(name)}")
            time.sleep(options.poll_interval_s)
        return Check("image", False, f"the probe did not finish in {PROBE_TIMEOUT_S:g} s", fix)
    except AzureError as exc:
        return Check("image", False, explain(exc, f"pulling {options.image}"), fix)
    finally:
        with contextlib.suppress(AzureError):
            client.container_groups.begin_delete(options.resource_group, name).result()
