"""A local ARM emulator: the calls the Azure backend makes, with real runtimes as containers.

An HTTPS server on 127.0.0.1 (certificate from trustme) that answers
Microsoft.ContainerInstance container groups (create, get, list, delete,
logs, region usage) and Microsoft.App container apps (create, get, list,
get revision, delete), with ARM's long-running-operation protocol
(https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/async-operations):
a create answers 201 with an Azure-AsyncOperation URL (and Retry-After), whose
operation status resource is `{"id", "name", "status": "InProgress" |
"Succeeded" | "Failed", "startTime", "endTime", "error": {"code", "message"}}`
(`error` only when it failed, and left out with `operation_errors = False`, as
a real status may leave it out); a delete answers 202 with a Location URL
that answers 202 while it runs and 204 when it is done. The URLs are
provider- and location-scoped with an api-version, as ARM's are; clients must
treat them as opaque. Errors have ARM's body, `{"error": {"code", "message"}}`.

Every container group, and every container app, is a real
`python -m minions.runtime` process started with its environment (secure
values and secrets included). A group's runs on a free port of 127.0.0.1, which
the group then reports as its IP address and port once ACI would (its instance
view goes Pending, then Running, after `provision_delay_s`). An app's runs on
127.0.0.1 at the ingress's exposedPort, standing in for the environment's TCP
ingress, and the app reports an FQDN `<app>.<environment>.localhost`: ARM never
hands out an IP for an app, and only this emulator uses `.localhost` names, which
gRPC's resolver maps to loopback (RFC 6761, section 6.3). Deleting either kills
the process. Like ARM, no answer ever carries a secure value or a secret.

Faults for tests: `throttle` (429 with Retry-After), `fail` (5xx), `reset`
(a connection closed unanswered), `provisioning_errors` (a create whose
operation fails, as a bad image does), quota
limits (`group_limit`, `core_limit`: 409 ContainerGroupQuotaReached, for cores with
"container group quota 'StandardCores' exceeded" in the message, as ACI answers), and
`never_start` (a group that stays Waiting). Every request's method, path
and body is recorded in `requests`.

Container group requests are refused as ARM refuses them, each rule citing
its source (`_check_api_version`, `_check_group`): an api-version other than
the SDK's, a name outside ARM's rule, a missing osType, a restartPolicy or
osType outside its enum, sizes not to 0.1 or over 4 vCPU / 16 GB, tags past
ARM's limits. Container app requests are refused likewise (`_create_app`,
`_check_app_resources`): an environment not in `environments`, a workload
profile it lacks, TCP ingress in an environment without `vnetConfiguration`,
a CPU/memory total that is not a listed pair of the profile, a taken exposed port.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import ssl
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import trustme

from minions.backend import BackendContext
from minions_azure import AzureBackend

ARM_TOKEN = "emulator-arm-token-not-a-secret"
ACI = "Microsoft.ContainerInstance"
SUB = r"/subscriptions/(?P<sub>[^/]+)"
RG = SUB + r"/resourceGroups/(?P<rg>[^/]+)"
ROUTES: list[tuple[str, str, str]] = [
    ("PUT", RG + rf"/providers/{ACI}/containerGroups/(?P<name>[^/]+)", "create_group"),
    ("GET", RG + rf"/providers/{ACI}/containerGroups/(?P<name>[^/]+)", "get_group"),
    ("DELETE", RG + rf"/providers/{ACI}/containerGroups/(?P<name>[^/]+)", "delete_group"),
    ("GET", RG + rf"/providers/{ACI}/containerGroups", "list_groups"),
    ("GET", SUB + rf"/providers/{ACI}/containerGroups", "list_all_groups"),
    ("GET", RG + rf"/providers/{ACI}/containerGroups/(?P<name>[^/]+)/containers/"
     r"(?P<container>[^/]+)/logs", "logs"),
    ("GET", SUB + rf"/providers/{ACI}/locations/(?P<loc>[^/]+)/usages", "usage"),
    ("GET", SUB + r"/providers/(?P<ns>[^/]+)/locations/(?P<loc>[^/]+)/operationStatuses/"
     r"(?P<op>[^/]+)", "operation"),
    ("GET", SUB + r"/providers/(?P<ns>[^/]+)/locations/(?P<loc>[^/]+)/operationResults/"
     r"(?P<op>[^/]+)", "operation_result"),
    ("PUT", RG + r"/providers/Microsoft.App/containerApps/(?P<name>[^/]+)", "create_app"),
    ("GET", RG + r"/providers/Microsoft.App/containerApps/(?P<name>[^/]+)", "get_app"),
    ("DELETE", RG + r"/providers/Microsoft.App/containerApps/(?P<name>[^/]+)", "delete_app"),
    ("GET", RG + r"/providers/Microsoft.App/containerApps", "list_apps"),
    ("GET", RG + r"/providers/Microsoft.App/containerApps/(?P<name>[^/]+)/revisions/"
     r"(?P<revision>[^/]+)", "get_revision"),
]
COMPILED = [(m, re.compile("^" + p + "$", re.IGNORECASE), op) for m, p, op in ROUTES]


ACI_API_VERSION = "2023-05-01"
"""The api-version azure-mgmt-containerinstance 10.1.0 sends (its _configuration.py); ARM
refuses an api-version the provider does not serve, and a request with none."""
GROUP_OPS = {"create_group", "get_group", "delete_group", "list_groups", "list_all_groups",
             "logs", "usage"}
GROUP_NAME = re.compile(r"^(?=.{1,63}$)[a-z0-9]+(-[a-z0-9]+)*$")
# https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/resource-name-rules
# #microsoftcontainerinstance: containerGroups, 1-63 characters, lowercase letters, numbers
# and hyphens; can't start or end with a hyphen; consecutive hyphens aren't allowed.
RESTART_POLICIES = ("Always", "OnFailure", "Never")
OS_TYPES = ("Linux", "Windows")
# azure-mgmt-containerinstance models: ContainerGroupProperties._validation has containers
# and os_type required; ContainerGroupRestartPolicy and OperatingSystemTypes are the enums
# (CaseInsensitiveEnumMeta: the service reads them without regard to case), as the REST
# reference says: https://learn.microsoft.com/en-us/rest/api/container-instances/
# container-groups/create-or-update
MAX_GROUP_VCPUS, MAX_GROUP_MEMORY_GB, SIZE_STEP = 4.0, 16.0, 0.1
# https://learn.microsoft.com/en-us/azure/container-instances/container-instances-region-
# availability: a Linux container group takes at most 4 vCPU and 16 GB by default; CPU and
# memory to one decimal place (`az container create --cpu/--memory`).
TAG_VALUE_MAX, TAG_NAME_MAX, TAGS_MAX = 256, 512, 50
# https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/tag-resources
# #limitations: at most 50 tags, names of 512 characters, values of 256.


def _check_api_version(query: str, version: str) -> None:
    """ARM refuses a request without api-version, or with one the provider does not serve
    (https://learn.microsoft.com/en-us/rest/api/azure/#uri-parameters: api-version is a
    required query parameter of every call)."""
    asked = parse_qs(query).get("api-version")
    if not asked:
        raise ArmError(400, "MissingApiVersionParameter",
                       "The api-version query parameter (?api-version=) is required for all "
                       "requests.")
    if asked[0] != version:
        raise ArmError(400, "InvalidApiVersionParameter",
                       f"The api-version '{asked[0]}' is invalid. The supported versions are "
                       f"'{version}'.")


def _check_group(name: str, body: dict[str, Any]) -> None:
    """What ARM and ACI refuse in a container group's PUT, as they refuse it."""
    if not GROUP_NAME.match(name):
        raise ArmError(400, "InvalidContainerGroupName",
                       f"The container group name '{name}' is invalid. The container group "
                       "name must contain no more than 63 characters and only lowercase "
                       "alphanumeric characters and '-'. It cannot start or end with '-' and "
                       "cannot have two consecutive '-'.")
    tags = body.get("tags") or {}
    if len(tags) > TAGS_MAX or any(len(k) > TAG_NAME_MAX or len(str(v)) > TAG_VALUE_MAX
                                   for k, v in tags.items()):
        raise ArmError(400, "InvalidTag", f"The tags are invalid: at most {TAGS_MAX} tags, "
                       f"names of {TAG_NAME_MAX} and values of {TAG_VALUE_MAX} characters.")
    props = body.get("properties")
    if not isinstance(props, dict) or not props.get("containers"):
        raise ArmError(400, "InvalidRequestContent", "The request content was invalid and "
                       "could not be deserialized: 'Required property 'containers' not found "
                       "in JSON.'")
    for field_name, allowed in (("osType", OS_TYPES), ("restartPolicy", RESTART_POLICIES)):
        value = props.get(field_name)
        if value is None and field_name == "osType":
            raise ArmError(400, "InvalidRequestContent", "The request content was invalid "
                           "and could not be deserialized: 'Required property 'osType' not "
                           "found in JSON.'")
        if value is not None and str(value).lower() not in {a.lower() for a in allowed}:
            raise ArmError(400, "InvalidRequestContent", "The request content was invalid "
                           f"and could not be deserialized: 'Error converting value "
                           f"\"{value}\" to type '{field_name}': one of {', '.join(allowed)}.'")
    cpu = memory = 0.0
    for container in props["containers"]:
        requests = container.get("properties", {}).get("resources", {}).get("requests", {})
        for key in ("cpu", "memoryInGB"):
            value = requests.get(key)
            if not isinstance(value, (int, float)) or value <= 0 \
                    or abs(value * 10 - round(value * 10)) > 1e-6:
                raise ArmError(400, "InvalidContainerResourceRequest",
                               f"The '{key}' request {value!r} of container "
                               f"'{container.get('name')}' is invalid: a positive number to "
                               "one decimal place.")
        cpu += float(requests["cpu"])
        memory += float(requests["memoryInGB"])
    if cpu > MAX_GROUP_VCPUS + 1e-9 or memory > MAX_GROUP_MEMORY_GB + 1e-9:
        raise ArmError(400, "ResourceRequestsNotSupported",
                       f"The resource requests are not supported in the location: "
                       f"'{cpu:g}' CPU '{memory:g}' GB memory 'Linux' OS; the most a container "
                       f"group takes is {MAX_GROUP_VCPUS:g} CPU and {MAX_GROUP_MEMORY_GB:g} GB.")


APP_SIZES_DOC = "https://learn.microsoft.com/en-us/azure/container-apps/containers#allocations"
APP_SIZES: dict[str, list[tuple[float, float]]] = {
    # (vCPUs, GiB) in all of an app's containers, per workload profile type: Consumption's
    # table in APP_SIZES_DOC (0.25/0.5Gi ... 4.0/8.0Gi); a serverless GPU profile's one size
    # (https://learn.microsoft.com/en-us/azure/container-apps/workload-profiles-overview#profile-types)
    "Consumption": [(0.25 * i, 0.5 * i) for i in range(1, 17)],
    "Consumption-GPU-NC8as-T4": [(8.0, 56.0)],
    "Consumption-GPU-NC24-A100": [(24.0, 220.0)],
}


def _check_app_resources(containers: list[dict[str, Any]], profile_type: str) -> None:
    """An app's CPU and memory totals must be one listed pair of its profile (APP_SIZES_DOC);
    ARM refuses others with ContainerAppInvalidResourceTotal, listing the pairs."""
    cpu, gib = 0.0, 0.0
    for container in containers:
        resources = container.get("resources") or {}
        memory = re.fullmatch(r"(\d+(?:\.\d+)?)Gi", str(resources.get("memory", "")))
        if memory is None:
            raise ArmError(400, "ContainerAppInvalidMemoryFormat",
                           f"memory {resources.get('memory')!r} is not a quantity in Gi")
        cpu += float(resources.get("cpu") or 0)
        gib += float(memory.group(1))
    pairs = APP_SIZES[profile_type]
    if not any(abs(cpu - c) < 1e-9 and abs(gib - g) < 1e-9 for c, g in pairs):
        listed = "; ".join(f"[cpu: {c:g}, memory: {g:.1f}Gi]" for c, g in pairs)
        raise ArmError(400, "ContainerAppInvalidResourceTotal",
                       f"The total requested CPU and memory resources for this application "
                       f"(CPU: {cpu:g}, memory: {gib:g}Gi) is invalid. Total CPU and memory "
                       f"for all containers defined in a Container App must add up to one of "
                       f"the following CPU - Memory combinations: {listed}")


class ArmError(Exception):
    def __init__(self, status: int, code: str, message: str,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message
        self.headers = headers or {}


@dataclass
class Recorded:
    method: str
    path: str
    body: str


@dataclass
class Fault:
    op: str
    count: int
    status: int
    code: str
    retry_after: float | None = None


@dataclass
class Runtime:
    """One runtime process: a container group's container, or a job execution."""

    name: str
    process: subprocess.Popen[bytes] | None
    port_file: Path
    log_file: Path
    started: float = field(default_factory=time.time)
    stopped: bool = False

    def port(self) -> int | None:
        try:
            return int(self.port_file.read_text().strip())
        except (OSError, ValueError):
            return None

    def exit_code(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def kill(self) -> None:
        self.stopped = True
        proc = self.process
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)


@dataclass
class Operation:
    done_at: float
    done: threading.Event | None = None
    error: tuple[str, str] | None = None
    started: float = field(default_factory=time.time)
    scope: str = ""
    """/subscriptions/<sub>/providers/<namespace>/locations/<region>: where its URLs live."""


class ArmEmulator:
    def __init__(self, workdir: Path, resource_groups: tuple[str, ...] = ("minions-rg",),
                 subscription: str = "00000000-0000-0000-0000-000000000000",
                 provision_delay_s: float = 0.1) -> None:
        self.workdir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.subscription = subscription
        self.resource_groups = {g.lower() for g in resource_groups}
        self.provision_delay_s = provision_delay_s
        self.group_limit = 100
        self.core_limit = 100.0
        self.never_start = 0
        self.provisioning_errors: list[tuple[str, str]] = []
        """(code, message) of the next creates whose provisioning fails (e.g. a bad image)."""
        self.faults: list[Fault] = []
        self.requests: list[Recorded] = []
        self.groups: dict[str, dict[str, Any]] = {}
        self.group_runtimes: dict[str, Runtime] = {}
        self.apps: dict[str, dict[str, Any]] = {}
        self.environments: dict[str, dict[str, Any]] = {
            "minions-env": {
                # as infra/azure/main.bicep deploys it with gpuType = A100
                "vnetConfiguration": {"internal": True, "infrastructureSubnetId":
                                      f"/subscriptions/{subscription}/resourceGroups/"
                                      "minions-rg/providers/Microsoft.Network/virtualNetworks/"
                                      "minions-vnet/subnets/containerapps"},
                "workloadProfiles": [
                    {"name": "Consumption", "workloadProfileType": "Consumption"},
                    {"name": "gpu", "workloadProfileType": "Consumption-GPU-NC24-A100"}]}}
        """Managed environments by name (lowercase): their `properties`, as ARM has them."""
        self.app_runtimes: dict[str, Runtime] = {}
        self.operation_errors = True
        """Whether a failed operation's status carries its `error` (ARM's may not)."""
        self.all_runtimes: list[Runtime] = []
        self.operations: dict[str, Operation] = {}
        self.lock = threading.RLock()
        ca = trustme.CA()
        self.ca_file = workdir / "arm-ca.pem"
        ca.cert_pem.write_to_path(str(self.ca_file))
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        ca.issue_cert("127.0.0.1", "localhost").configure_cert(context)
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(self))
        self.server.daemon_threads = True
        self.server.socket = context.wrap_socket(self.server.socket, server_side=True)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    # ------------------------------------------------------------------ for tests
    @property
    def endpoint(self) -> str:
        return f"https://127.0.0.1:{self.server.server_address[1]}"

    def options(self, **extra: Any) -> dict[str, Any]:
        """A `[backend.azure]` table that points the backend at this emulator."""
        return {"subscription_id": self.subscription, "resource_group": "minions-rg",
                "region": "eastus", "image": "minions.azurecr.io/minions:test",
                "endpoint": self.endpoint, "ca_bundle": str(self.ca_file),
                "static_token": ARM_TOKEN, "poll_interval_s": 0.1, "doctor_probe": True,
                **extra}

    def environment(self) -> dict[str, str]:
        """The same, as MINIONS_AZURE_* variables (for `minions gc`)."""
        return {f"MINIONS_AZURE_{k.upper()}": str(v) for k, v in self.options().items()}

    def throttle(self, op: str, count: int, retry_after: float = 1.0) -> None:
        self.faults.append(Fault(op, count, 429, "TooManyRequests", retry_after))

    def reset(self, op: str, count: int) -> None:
        """The next `count` requests of `op` have their connection closed, unanswered."""
        self.faults.append(Fault(op, count, 0, "ConnectionReset"))

    def fail(self, op: str, count: int, status: int = 500,
             code: str = "InternalServerError") -> None:
        self.faults.append(Fault(op, count, status, code))

    def live_processes(self) -> list[Runtime]:
        return [r for r in self.all_runtimes if r.exit_code() is None and r.process is not None]

    def wait_no_live_processes(self, timeout_s: float = 10.0) -> list[Runtime]:
        """Wait up to timeout_s for every runtime to exit; the ones still alive."""
        deadline = time.monotonic() + timeout_s
        while self.live_processes() and time.monotonic() < deadline:
            time.sleep(0.1)
        return self.live_processes()

    def bodies(self) -> list[str]:
        return [r.body for r in self.requests if r.body]

    def close(self) -> None:
        for runtime in list(self.all_runtimes):
            runtime.kill()
        self.server.shutdown()
        self.server.server_close()

    # ------------------------------------------------------------------ dispatch
    def handle(self, method: str, path: str, body: str, auth: str,
               query: str = "") -> tuple[int, Any, dict]:
        self.requests.append(Recorded(method, path, body))
        if auth != f"Bearer {ARM_TOKEN}":
            raise ArmError(401, "InvalidAuthenticationToken", "The access token is invalid.")
        for m, pattern, op in COMPILED:
            match = pattern.match(path)
            if m == method and match:
                self._inject(op)
                if op in GROUP_OPS:
                    _check_api_version(query, ACI_API_VERSION)
                args = match.groupdict()
                if "rg" in args and args["rg"].lower() not in self.resource_groups:
                    raise ArmError(404, "ResourceGroupNotFound",
                                   f"Resource group '{args['rg']}' could not be found.")
                with self.lock:
                    result: tuple[int, Any, dict] = getattr(self, "_" + op)(
                        json.loads(body) if body else None, **args)
                    return result
        raise ArmError(404, "InvalidResourceType", f"no route for {method} {path}")

    def _inject(self, op: str) -> None:
        with self.lock:
            for fault in self.faults:
                if fault.op == op and fault.count > 0:
                    fault.count -= 1
                    headers = ({"Retry-After": f"{fault.retry_after:g}"}
                               if fault.retry_after is not None else {})
                    raise ArmError(fault.status, fault.code, f"injected {fault.code}", headers)

    def _new_operation(self, scope: str, error: tuple[str, str] | None = None,
                       done: threading.Event | None = None) -> str:
        op = str(uuid.uuid4())
        self.operations[op] = Operation(time.time() + self.provision_delay_s, done, error,
                                        scope=scope)
        return op

    @staticmethod
    def _scope(sub: str, namespace: str, location: str | None) -> str:
        return f"/subscriptions/{sub}/providers/{namespace}/locations/{location or 'eastus'}"

    def _retry_after(self) -> dict[str, str]:
        return {"Retry-After": f"{max(1, round(self.provision_delay_s)):d}"}

    def _async_headers(self, op: str) -> dict[str, str]:
        url = f"{self.endpoint}{self.operations[op].scope}/operationStatuses/{op}"
        return {"Azure-AsyncOperation": f"{url}?api-version=2023-05-01", **self._retry_after()}

    def _location_headers(self, op: str) -> dict[str, str]:
        url = f"{self.endpoint}{self.operations[op].scope}/operationResults/{op}"
        return {"Location": f"{url}?api-version=2023-05-01", **self._retry_after()}

    def _finished(self, op: str) -> Operation:
        operation = self.operations.get(op)
        if operation is None:
            raise ArmError(404, "OperationNotFound", f"operation {op} is unknown")
        return operation

    @staticmethod
    def _running(operation: Operation) -> bool:
        return time.time() < operation.done_at or bool(operation.done
                                                       and not operation.done.is_set())

    def _operation(self, _: Any, sub: str, ns: str, loc: str, op: str) -> tuple[int, Any, dict]:
        """The operation status resource of the ARM async-operations doc."""
        operation = self._finished(op)
        stamp = "%Y-%m-%dT%H:%M:%SZ"
        body: dict[str, Any] = {"id": f"{operation.scope}/operationStatuses/{op}", "name": op,
                                "startTime": time.strftime(stamp, time.gmtime(operation.started))}
        if self._running(operation):
            return 200, {**body, "status": "InProgress"}, self._retry_after()
        body["endTime"] = time.strftime(stamp, time.gmtime(operation.done_at))
        if operation.error:
            code, message = operation.error
            if self.operation_errors:
                body["error"] = {"code": code, "message": message}
            return 200, {**body, "status": "Failed"}, {}
        return 200, {**body, "status": "Succeeded"}, {}

    def _operation_result(self, _: Any, sub: str, ns: str, loc: str,
                          op: str) -> tuple[int, Any, dict]:
        """A Location URL: 202 while it runs, then 204 (the doc's answer for a delete)."""
        operation = self._finished(op)
        if self._running(operation):
            return 202, None, self._location_headers(op)
        if operation.error:
            code, message = operation.error
            raise ArmError(409, code, message)
        return 204, None, {}

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, env_vars: dict[str, str], command: list[str] | None,
               port: int = 0) -> Runtime:
        port_file = self.workdir / f"{name}.port"
        log_file = self.workdir / f"{name}.log"
        port_file.unlink(missing_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_")}
        env.update(env_vars)
        env.update({"MINIONS_HOST": "127.0.0.1", "MINIONS_PORT": str(port),
                    "MINIONS_PORT_FILE": str(port_file)})
        argv = list(command) if command else ["python", "-m", "minions.runtime"]
        if argv[0] == "python":
            argv[0] = sys.executable
        with log_file.open("ab") as log:
            proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    close_fds=True)
        runtime = Runtime(name, proc, port_file, log_file)
        self.all_runtimes.append(runtime)
        return runtime

    def _kill_later(self, runtimes: list[Runtime]) -> threading.Event:
        done = threading.Event()

        def kill() -> None:
            for runtime in runtimes:
                runtime.kill()
            done.set()
        threading.Thread(target=kill, daemon=True).start()
        return done

    # ------------------------------------------------------------------ container groups
    def _create_group(self, body: dict[str, Any], sub: str, rg: str,
                      name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        _check_group(name, body)
        props = body.get("properties", {})
        if props.get("restartPolicy") is None:
            raise ArmError(400, "InvalidRequestContent", "restartPolicy is required here")
        cores = sum(float(c["properties"]["resources"]["requests"]["cpu"])
                    for c in props.get("containers", []))
        if key not in self.groups:
            if len(self.groups) + 1 > self.group_limit:
                raise ArmError(409, "ContainerGroupQuotaReached",
                               f"Resource type 'Microsoft.ContainerInstance/containerGroups' "
                               f"has reached the quota of {self.group_limit} in this region.")
            if self._cores_in_use() + cores > self.core_limit:
                # ACI answers the cores quota with the group quota's code, naming StandardCores
                # (MicrosoftDocs/azure-docs issue 51738; Red Hat AAP on Azure, resource quotas)
                raise ArmError(409, "ContainerGroupQuotaReached",
                               f"Resource type '{ACI}/containerGroups' container group quota "
                               f"'StandardCores' exceeded in region "
                               f"'{body.get('location', 'eastus')}'. Limit: "
                               f"'{self.core_limit:g}', Usage: '{self._cores_in_use():g}' "
                               f"Requested: '{cores:g}'.")
        container = props["containers"][0]["properties"]
        env = {v["name"]: v.get("value", v.get("secureValue", ""))
               for v in container.get("environmentVariables", [])}
        error = self.provisioning_errors.pop(0) if self.provisioning_errors else None
        stays_waiting = error is None and self.never_start > 0
        self.never_start -= 1 if stays_waiting else 0
        if error or stays_waiting:   # no container: a failed pull, or no capacity
            runtime = Runtime(name, None, self.workdir / f"{name}.port",
                              self.workdir / f"{name}.log")
        else:
            runtime = self._spawn(name, env, container.get("command"))
        self.groups[key] = {**body, "name": name, "rg": rg, "cores": cores,
                            "id": f"/subscriptions/{sub}/resourceGroups/{rg}/providers/{ACI}/"
                                  f"containerGroups/{name}"}
        self.group_runtimes[key] = runtime
        self.groups[key]["failed"] = error[1] if error else ""
        op = self._new_operation(self._scope(sub, ACI, body.get("location")), error)
        return 201, self._group_view(key, provisioning="Pending"), self._async_headers(op)

    def _cores_in_use(self) -> float:
        return sum(float(g["cores"]) for g in self.groups.values())

    def _group_view(self, key: str, provisioning: str | None = None) -> dict[str, Any]:
        group, runtime = self.groups[key], self.group_runtimes[key]
        props = json.loads(json.dumps(group.get("properties", {})))
        for container in props.get("containers", []):
            for var in container["properties"].get("environmentVariables", []):
                var.pop("secureValue", None)   # ARM never returns secure values
        for cred in props.get("imageRegistryCredentials", []):
            cred.pop("password", None)
        code = runtime.exit_code()
        port = runtime.port()
        done = time.time() >= self.operations_done_at(key)
        current: dict[str, Any]
        if runtime.process is None or (not done and code is None):  # ACI: Pending, then Running
            current = {"state": "Waiting", "detailStatus": "Pulling image"}
            group_state = "Pending"
        elif code is None and not runtime.stopped:
            current = {"state": "Running", "detailStatus": ""}
            group_state = "Running"
        else:
            current = {"state": "Terminated", "exitCode": code if code is not None else 143,
                       "detailStatus": "Completed" if code == 0 else "Error"}
            group_state = "Succeeded" if code == 0 else "Failed"
        events = []
        if group.get("failed") and done:   # ACI tells a failed pull in the container's events
            image = props["containers"][0]["properties"].get("image")
            events = [{"count": 1, "name": "Failed", "type": "Warning",
                       "message": f"Failed to pull image \"{image}\": {group['failed']}"}]
        props["containers"][0]["properties"]["instanceView"] = {
            "restartCount": 0, "currentState": current, "events": events}
        props["instanceView"] = {"state": group_state, "events": []}
        ip = props.get("ipAddress")
        if ip is not None and port is not None and group_state == "Running":
            ip["ip"] = "127.0.0.1"
            ip["ports"] = [{"port": port, "protocol": "TCP"}]
        props["provisioningState"] = provisioning or (
            "Failed" if done and group.get("failed") else "Succeeded" if done else "Pending")
        return {"id": group["id"], "name": group["name"], "location": group.get("location"),
                "type": f"{ACI}/containerGroups", "tags": group.get("tags", {}),
                "properties": props}

    def operations_done_at(self, key: str) -> float:
        return self.group_runtimes[key].started + self.provision_delay_s

    def _get_group(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        if key not in self.groups:
            raise ArmError(404, "ResourceNotFound", f"container group '{name}' not found")
        return 200, self._group_view(key), {}

    def _delete_group(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        if key not in self.groups:
            return 204, None, {}
        self.groups.pop(key)
        runtime = self.group_runtimes.pop(key)
        op = self._new_operation(self._scope(sub, ACI, None), done=self._kill_later([runtime]))
        return 202, None, self._location_headers(op)

    def _list_groups(self, _: Any, sub: str, rg: str) -> tuple[int, Any, dict]:
        views = [self._group_view(k) for k in self.groups if k.startswith(rg.lower() + "/")]
        for view in views:     # ARM's list leaves out the instance views
            view["properties"].pop("instanceView", None)
            for c in view["properties"].get("containers", []):
                c["properties"].pop("instanceView", None)
        return 200, {"value": views}, {}

    def _list_all_groups(self, _: Any, sub: str) -> tuple[int, Any, dict]:
        return 200, {"value": [self._group_view(k) for k in self.groups]}, {}

    def _logs(self, _: Any, sub: str, rg: str, name: str,
              container: str) -> tuple[int, Any, dict]:
        runtime = self.group_runtimes.get(f"{rg.lower()}/{name}")
        if runtime is None:
            raise ArmError(404, "ResourceNotFound", f"container group '{name}' not found")
        try:
            content = runtime.log_file.read_text(errors="replace")
        except OSError:
            content = ""
        return 200, {"content": content}, {}

    def _usage(self, _: Any, sub: str, loc: str) -> tuple[int, Any, dict]:
        def usage(name: str, current: float, limit: float) -> dict[str, Any]:
            return {"unit": "Count", "currentValue": int(current), "limit": int(limit),
                    "name": {"value": name, "localizedValue": name}}
        return 200, {"value": [usage("ContainerGroups", len(self.groups), self.group_limit),
                               usage("StandardCores", self._cores_in_use(), self.core_limit)]}, {}

    # ------------------------------------------------------------------ container apps
    def _create_app(self, body: dict[str, Any], sub: str, rg: str,
                    name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        props = body.get("properties", {})
        # names: 2-32 lowercase letters, digits, dashes; a letter first, no dash last
        # (https://learn.microsoft.com/en-us/azure/azure-resource-manager/management/resource-name-rules#microsoftapp)
        if not re.match(r"^[a-z][a-z0-9-]{0,30}[a-z0-9]$", name) or "--" in name:
            raise ArmError(400, "ContainerAppInvalidName", f"Invalid ContainerApp name '{name}'.")
        env_name = (props.get("environmentId") or "").rsplit("/", 1)[-1].lower()
        env_props = self.environments.get(env_name)
        if env_props is None:
            raise ArmError(404, "ManagedEnvironmentNotFound",
                           f"managed environment '{env_name}' not found")
        profiles = {p["name"]: p["workloadProfileType"]
                    for p in env_props.get("workloadProfiles", [])}
        profile = props.get("workloadProfileName")
        if profile not in profiles:
            raise ArmError(400, "WorkloadProfileNotFound",
                           f"no workload profile named '{profile}' in the environment")
        ingress = props.get("configuration", {}).get("ingress") or {}
        if ingress.get("transport") != "tcp" or not ingress.get("targetPort"):
            raise ArmError(400, "InvalidRequestContent", "this emulator serves TCP ingress only")
        # TCP ingress is only for apps in an environment with a custom VNet
        # (https://learn.microsoft.com/en-us/azure/container-apps/ingress-overview#tcp). The
        # code is descriptive: ARM's own code for this refusal is not confirmed here.
        if not env_props.get("vnetConfiguration"):
            raise ArmError(400, "ContainerAppTcpIngressRequiresVnet",
                           "TCP ingress requires a managed environment with a custom VNet "
                           "(vnetConfiguration)")
        _check_app_resources(props["template"]["containers"], profiles[profile])
        exposed = int(ingress.get("exposedPort") or ingress["targetPort"])
        if ingress.get("external"):   # unique per environment (az containerapp ingress enable
            for other_key, other in self.apps.items():  # --exposed-port)
                theirs = other["properties"]["configuration"]["ingress"]
                if other_key != key and theirs.get("external") \
                        and other["properties"].get("environmentId") == props.get("environmentId") \
                        and int(theirs.get("exposedPort") or theirs["targetPort"]) == exposed:
                    raise ArmError(400, "ContainerAppExposedPortInUse",
                                   f"exposedPort {exposed} is used by {other['name']} in this "
                                   "environment")
        secrets = {s["name"]: s.get("value", "")
                   for s in props.get("configuration", {}).get("secrets", [])}
        container = props["template"]["containers"][0]
        env = {v["name"]: v["value"] if "value" in v else secrets[v["secretRef"]]
               for v in container.get("env", [])}
        if key in self.app_runtimes:
            self.app_runtimes.pop(key).kill()
        # the environment's ingress, played by 127.0.0.1:exposedPort
        self.app_runtimes[key] = self._spawn(name, env, container.get("command"), exposed)
        environment = (props.get("environmentId") or "env").rsplit("/", 1)[-1].lower()
        self.apps[key] = {
            **body, "name": name, "created": time.time(), "environment": environment,
            "revision": f"{name}--{uuid.uuid4().hex[:7]}",
            "id": f"/subscriptions/{sub}/resourceGroups/{rg}/providers/Microsoft.App/"
                  f"containerApps/{name}"}
        op = self._new_operation(self._scope(sub, "Microsoft.App", body.get("location")))
        return 201, self._app_view(key, "InProgress"), self._async_headers(op)

    def _app_view(self, key: str, provisioning: str | None = None) -> dict[str, Any]:
        app, runtime = self.apps[key], self.app_runtimes[key]
        props = json.loads(json.dumps(app.get("properties", {})))
        for secret in props.get("configuration", {}).get("secrets", []):
            secret.pop("value", None)          # ARM never returns secret values
        done = time.time() >= app["created"] + self.provision_delay_s
        props["provisioningState"] = provisioning or ("Succeeded" if done else "InProgress")
        alive = runtime.exit_code() is None and not runtime.stopped
        props["runningStatus"] = "Running" if done and alive else "Progressing"
        props["latestRevisionName"] = app["revision"]
        if done and alive and runtime.port() is not None:
            props["latestReadyRevisionName"] = app["revision"]
        domain = f"{app['environment']}.localhost"
        props["configuration"]["ingress"]["fqdn"] = f"{app['name']}.{domain}"
        props["latestRevisionFqdn"] = f"{app['revision']}.{domain}"
        return {"id": app["id"], "name": app["name"], "location": app.get("location"),
                "type": "Microsoft.App/containerApps", "tags": app.get("tags", {}),
                "properties": props}

    def _app(self, rg: str, name: str) -> str:
        key = f"{rg.lower()}/{name}"
        if key not in self.apps:
            raise ArmError(404, "ResourceNotFound", f"container app '{name}' not found")
        return key

    def _get_app(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        return 200, self._app_view(self._app(rg, name)), {}

    def _list_apps(self, _: Any, sub: str, rg: str) -> tuple[int, Any, dict]:
        return 200, {"value": [self._app_view(k) for k in self.apps
                               if k.startswith(rg.lower() + "/")]}, {}

    def _get_revision(self, _: Any, sub: str, rg: str, name: str,
                      revision: str) -> tuple[int, Any, dict]:
        key = self._app(rg, name)
        app, runtime = self.apps[key], self.app_runtimes[key]
        if revision != app["revision"]:
            raise ArmError(404, "ResourceNotFound", f"revision '{revision}' not found")
        code = runtime.exit_code()
        state = ("Running" if code is None and runtime.port() is not None
                 else "Processing" if code is None else "Failed")
        props: dict[str, Any] = {"runningState": state, "replicas": 1 if code is None else 0,
                                 "provisioningState": "Provisioned", "active": True,
                                 "healthState": "Healthy" if state == "Running" else "None"}
        if code is not None:
            props["healthState"] = "Unhealthy"
            props["provisioningError"] = f"container '{runtime.name}' exited with code {code}"
        return 200, {"id": f"{app['id']}/revisions/{revision}", "name": revision,
                     "type": "Microsoft.App/containerApps/revisions", "properties": props}, {}

    def _delete_app(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        app = self.apps.pop(key, None)
        if app is None:
            return 204, None, {}
        runtime = self.app_runtimes.pop(key)
        op = self._new_operation(self._scope(sub, "Microsoft.App", app.get("location")),
                                 done=self._kill_later([runtime]))
        return 202, None, self._location_headers(op)


def _handler(emulator: ArmEmulator) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:
            pass

        def _serve(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(length).decode() if length else ""
            path, _, query = self.path.partition("?")
            try:
                status, payload, headers = emulator.handle(
                    self.command, path, body, self.headers.get("Authorization", ""), query)
            except ArmError as exc:
                if exc.status == 0:          # a reset: close without an answer
                    self.close_connection = True
                    self.connection.close()
                    return
                status, headers = exc.status, exc.headers
                payload = {"error": {"code": exc.code, "message": exc.message}}
            data = json.dumps(payload).encode() if payload is not None else b""
            self.send_response(status)
            for key, value in headers.items():
                self.send_header(key, value)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.send_header("x-ms-request-id", uuid.uuid4().hex)
            self.end_headers()
            self.wfile.write(data)

        do_GET = do_PUT = do_POST = do_DELETE = do_PATCH = _serve

    return Handler


def make_backend(emulator: ArmEmulator, tmp_path: Path, run_id: str = "contract",
                 **options: object) -> AzureBackend:
    """An AzureBackend with the real SDK clients pointed at `emulator` (it serves TLS: the
    specs carry the certificate, `contract_credentials` pins it).

    Here, not in conftest.py: the AWS tests have a conftest too, and a
    `from conftest import ...` would get whichever was imported first."""
    return AzureBackend(BackendContext(runs_root=tmp_path / "runs", run_id=run_id,
                                       options=emulator.options(**options)))
