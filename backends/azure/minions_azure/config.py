"""The Azure backend's options: the `[backend.azure]` table, or MINIONS_AZURE_* variables.

Every option can come from the run's TOML file or from the environment
(`MINIONS_AZURE_<NAME>` in capitals, e.g. MINIONS_AZURE_RESOURCE_GROUP); the
file wins. `minions gc` and `minions doctor` build the backend without a run,
so the environment is how they reach the same subscription. Options are
checked when they load, and each error names the option and the fix.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

from minions.config import plugin_options
from minions.errors import ConfigError

SECTION = "backend.azure"
ENV_PREFIX = "MINIONS_AZURE_"
ARM_ENDPOINT = "https://management.azure.com"
LEARNER_KINDS = ("aci", "containerapps")
GPU_PROFILES = {
    # Container Apps serverless GPU workload profile types.
    "T4": "Consumption-GPU-NC8as-T4",
    "A100": "Consumption-GPU-NC24-A100",
}
GONE_OPTIONS = {
    "learner_address": "the GPU learner is now a Container App with TCP ingress, reached at the "
                       "FQDN ARM reports for it: remove learner_address (set learner_exposed_port "
                       "to change the port)",
}
"""Options of old that no longer exist, and what to do instead."""
MOVED_PRICES = {"vcpu_second": "vcpu_hour", "gb_second": "gb_hour", "gpu_second": "gpu_hour"}
"""Price options of old, now the core's `[backend.azure.prices]` table (backend_tables.py)."""
SIZINGS = ("exact", "round_up")
REQUIRED = {
    "subscription_id": "az account show --query id -o tsv",
    "resource_group": "the group you deployed infra/azure/main.bicep to",
    "image": "build and push infra/image/Dockerfile and give its name, e.g. "
             "myregistry.azurecr.io/minions:0.1.0",
}
"""The options a launch needs, and where each comes from."""
LEARNER_REQUIRED = {
    "containerapps_environment_id": "the output containerAppsEnvironmentId of "
                                    "infra/azure/main.bicep deployed with gpuType = T4 or A100",
}
"""The options a Container Apps learner needs as well (learner_kind = containerapps)."""
TARGET_FIELDS = (f"{SECTION}.subscription_id", f"{SECTION}.resource_group")
"""The options without which no call to ARM can be made."""
_NAME = re.compile(r"^[A-Za-z0-9._()-]{1,90}$")


@dataclass(frozen=True)
class AzureOptions:
    subscription_id: str = ""
    """Azure subscription that pays for the run (also AZURE_SUBSCRIPTION_ID)."""
    resource_group: str = ""
    """Resource group that holds every container group and job of the run."""
    region: str = "eastus"
    """Azure region (location) of the container groups, e.g. eastus, westeurope."""
    image: str = ""
    """Function image, e.g. myregistry.azurecr.io/minions:0.1.0 (infra/image/Dockerfile)."""
    gpu_image: str = ""
    """Image of the GPU learner (infra/image/Dockerfile.cuda); default: `image`."""
    registry_server: str = ""
    """Login server of a private registry (myregistry.azurecr.io); empty: a public image."""
    registry_identity: str = ""
    """Resource id of a user-assigned managed identity with AcrPull on the registry."""
    registry_username: str = ""
    """Registry user, when not pulling with a managed identity."""
    registry_password: str = dataclasses.field(default="", repr=False)
    """Registry password (use MINIONS_AZURE_REGISTRY_PASSWORD: the file is copied to the run's
    config.json); never shown in a repr."""
    subnet_id: str = ""
    """Resource id of a delegated subnet: groups get private IPs there, no public IP."""
    port: int = 50051
    """gRPC port every function listens on."""
    learner_kind: str = "aci"
    """Where the learner runs: aci (CPU container group) or containerapps (a GPU Container App
    with TCP ingress, one per learner; its environment must be VNet-integrated)."""
    containerapps_environment_id: str = ""
    """Resource id of the Container Apps environment with the GPU workload profile. It must
    have a custom VNet (infra/azure/main.bicep with deployVnet=true): Container Apps gives TCP
    ingress only to apps in such an environment
    (https://learn.microsoft.com/en-us/azure/container-apps/ingress-overview#tcp)."""
    gpu_type: str = "T4"
    """Serverless GPU of the learner app: T4 or A100."""
    gpu_profile_name: str = "gpu"
    """Name of the GPU workload profile in the environment (infra/azure/main.bicep: gpu)."""
    learner_exposed_port: int = 50051
    """TCP port the learner app's ingress exposes (`ingress.exposedPort`); the driver reaches the
    learner at the app's ingress FQDN and this port. An external TCP app's exposed port must be
    unique in its environment (`az containerapp ingress enable --exposed-port`), so two runs
    that share an environment need two ports."""
    max_container_groups: int = 100
    """Container groups per region allowed by the subscription (ACI default 100)."""
    max_cores: float = 100.0
    """vCPUs per region allowed by the subscription (ACI default 100)."""
    creates_per_hour: int = 300
    """Container group creates per hour allowed (ACI default 300)."""
    creates_per_5_minutes: int = 100
    """Container group creates per 5 minutes allowed (ACI default 100)."""
    deletes_per_hour: int = 300
    """Container group deletes per hour allowed (ACI default 300)."""
    deletes_per_5_minutes: int = 100
    """Container group deletes per 5 minutes allowed (ACI default 100)."""
    sizing: str = "exact"
    """exact: a function's vCPUs and memory must be an ACI size (0.1 steps, within the group
    limits), and a Container Apps learner's a listed CPU/memory pair (aca.CONSUMPTION_SIZES,
    aca.GPU_PROFILE_SIZES); else a clear error; round_up: run it at the next size up, billed
    at that size."""
    max_group_vcpus: float = 4.0
    """Largest vCPU request of one Linux container group in the region (ACI default 4)."""
    max_group_memory_gb: float = 16.0
    """Largest memory request in GB of one Linux container group in the region (default 16)."""
    create_spacing_s: float = 0.05
    """Seconds between two creates: a launch of many groups is paced."""
    retry_attempts: int = 6
    """Tries of one ARM call on transient errors (429, 5xx, connection resets)."""
    retry_max_wait_s: float = 60.0
    """Longest wait between two tries (a Retry-After above it is cut to it)."""
    poll_interval_s: float = 2.0
    """Seconds between two polls of a long-running ARM operation or a starting group."""
    endpoint: str = ARM_ENDPOINT
    """ARM endpoint; a local emulator's https://127.0.0.1:PORT in tests."""
    ca_bundle: str = ""
    """CA file that signs the endpoint's certificate (the emulator's); empty: system CAs."""
    static_token: str = dataclasses.field(default="", repr=False)
    """A fixed bearer token instead of DefaultAzureCredential: loopback endpoints only."""
    doctor_probe: bool = True
    """`minions doctor` pulls the image in a short probe group (costs a few seconds)."""

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any],
                     env: Mapping[str, str] | None = None) -> AzureOptions:
        moved = sorted(set(raw) & set(MOVED_PRICES))
        if moved:
            raise ConfigError(f"{SECTION}.{moved[0]}", "is no longer an option of the backend",
                              f"give prices per hour in [{SECTION}.prices] instead: "
                              f"{MOVED_PRICES[moved[0]]} = (your price per second) x 3600")
        gone = sorted(set(raw) & set(GONE_OPTIONS))
        if gone:
            raise ConfigError(f"{SECTION}.{gone[0]}", "is no longer an option of the backend",
                              GONE_OPTIONS[gone[0]])
        options = plugin_options(cls, SECTION, raw, os.environ if env is None else env,
                                  ENV_PREFIX, {"subscription_id": ("AZURE_SUBSCRIPTION_ID",)})
        options.check()
        return options

    def check(self) -> None:
        where = "backend.azure."
        if self.learner_kind not in LEARNER_KINDS:
            raise ConfigError(where + "learner_kind", f"{self.learner_kind!r} is not one of "
                              f"{', '.join(LEARNER_KINDS)}",
                              "aci for a CPU learner, containerapps for a GPU learner")
        if self.gpu_type not in GPU_PROFILES:
            raise ConfigError(where + "gpu_type", f"{self.gpu_type!r} is not T4 or A100")
        if not 1 <= self.port <= 65535:
            raise ConfigError(where + "port", f"{self.port} is not a TCP port")
        if self.sizing not in SIZINGS:
            raise ConfigError(where + "sizing", f"{self.sizing!r} is not one of "
                              f"{', '.join(SIZINGS)}", "exact to refuse a size ACI does not "
                              "take, round_up to run at the next size up")
        for name in ("max_container_groups", "creates_per_hour", "creates_per_5_minutes",
                     "deletes_per_hour", "deletes_per_5_minutes", "retry_attempts"):
            if getattr(self, name) < 1:
                raise ConfigError(where + name, "must be at least 1")
        for name in ("max_cores", "create_spacing_s", "retry_max_wait_s", "poll_interval_s"):
            if getattr(self, name) < 0:
                raise ConfigError(where + name, "must be >= 0")
        for name in ("max_group_vcpus", "max_group_memory_gb"):
            if getattr(self, name) < 0.1:
                raise ConfigError(where + name, "must be at least 0.1")
        if self.resource_group and not _NAME.match(self.resource_group):
            raise ConfigError(where + "resource_group", f"{self.resource_group!r} is not a "
                              "resource group name (1-90 letters, digits, . _ - ( ))")
        url = urlparse(self.endpoint)
        if url.scheme != "https" or not url.hostname:
            raise ConfigError(where + "endpoint", f"{self.endpoint!r} is not an https URL",
                              f"leave it unset for {ARM_ENDPOINT}")
        if self.static_token and not _is_loopback(url.hostname):
            raise ConfigError(where + "static_token", "is allowed only for a loopback endpoint "
                              "(a local emulator)", "remove it: Azure is reached with "
                              "DefaultAzureCredential (az login, a managed identity, ...)")
        if self.ca_bundle and not os.path.isfile(self.ca_bundle):
            raise ConfigError(where + "ca_bundle", f"{self.ca_bundle} is not a file")
        if self.registry_identity and self.registry_username:
            raise ConfigError(where + "registry_identity", "and registry_username are both set",
                              "pull with a managed identity or with a user, not both")
        if bool(self.registry_username) != bool(self.registry_password):
            raise ConfigError(where + "registry_username", "and registry_password go together",
                              "set MINIONS_AZURE_REGISTRY_PASSWORD as well")
        # a missing learner option is reported by missing() (doctor lists them all)
        if self.learner_kind == "containerapps" and not 1 <= self.learner_exposed_port <= 65535:
            raise ConfigError(where + "learner_exposed_port",
                              f"{self.learner_exposed_port} is not a TCP port")

    def missing(self) -> list[ConfigError]:
        """Every option a launch needs that is not set, each with its fix (doctor lists them
        all at once; require_target, require_image and require_learner raise the first)."""
        required = dict(REQUIRED)
        if self.learner_kind == "containerapps":
            required.update(LEARNER_REQUIRED)
        return [ConfigError(f"{SECTION}.{name}", "is not set" + (
                                " (learner_kind = containerapps needs it)"
                                if name in LEARNER_REQUIRED else ""),
                            f"set it in [{SECTION}] or {ENV_PREFIX}{name.upper()} ({hint})")
                for name, hint in required.items() if not getattr(self, name)]

    def require_target(self) -> None:
        """The options every call to Azure needs; a clear error when one is missing."""
        for error in self.missing():
            if error.field in TARGET_FIELDS:
                raise error

    def require_image(self) -> None:
        for error in self.missing():
            if error.field == f"{SECTION}.image":
                raise error

    def require_learner(self) -> None:
        """The options a Container Apps learner needs (learner_kind = containerapps)."""
        for error in self.missing():
            if error.field.rsplit(".", 1)[-1] in LEARNER_REQUIRED:
                raise error

    @property
    def gpu_workload_profile_type(self) -> str:
        return GPU_PROFILES[self.gpu_type]


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

