"""A local ARM emulator: the calls the Azure backend makes, with real runtimes as containers.

An HTTPS server on 127.0.0.1 (certificate from trustme) that answers
Microsoft.ContainerInstance container groups (create, get, list, delete,
logs, region usage) and Microsoft.App jobs (create, get, list, start, list,
get and stop executions, delete), with ARM's long-running-operation protocol:
a create answers 201 with an Azure-AsyncOperation URL to poll, a delete or
stop 202 with a Location URL. Errors have ARM's body,
`{"error": {"code", "message"}}`.

Every container group, and every job execution, is a real
`python -m minions.runtime` process started with the group's environment
(secure values included) on a free port of 127.0.0.1, which the group then
reports as its IP address and port; deleting the group kills the process.
Like ARM, no answer ever carries a secure value or a secret.

Faults for tests: `throttle` (429 with Retry-After), `fail` (5xx), `reset`
(a connection closed unanswered), `provisioning_errors` (a create whose
operation fails, as a bad image does), quota
limits (`group_limit`, `core_limit`: 409 ContainerGroupQuotaReached), and
`never_start` (a group that stays Waiting). Every request's method, path
and body is recorded in `requests`.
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
    ("GET", r"/operations/(?P<op>[^/]+)", "operation"),
    ("GET", r"/operationResults/(?P<op>[^/]+)", "operation_result"),
    ("PUT", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)", "create_job"),
    ("GET", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)", "get_job"),
    ("DELETE", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)", "delete_job"),
    ("GET", RG + r"/providers/Microsoft.App/jobs", "list_jobs"),
    ("POST", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)/start", "start_job"),
    ("GET", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)/executions/(?P<exe>[^/]+)",
     "get_execution"),
    ("GET", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)/executions", "list_executions"),
    ("POST", RG + r"/providers/Microsoft.App/jobs/(?P<name>[^/]+)/executions/(?P<exe>[^/]+)"
     r"/stop", "stop_execution"),
]
COMPILED = [(m, re.compile("^" + p + "$", re.IGNORECASE), op) for m, p, op in ROUTES]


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
        self.jobs: dict[str, dict[str, Any]] = {}
        self.executions: dict[str, dict[str, Runtime]] = {}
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
    def handle(self, method: str, path: str, body: str, auth: str) -> tuple[int, Any, dict]:
        self.requests.append(Recorded(method, path, body))
        if auth != f"Bearer {ARM_TOKEN}":
            raise ArmError(401, "InvalidAuthenticationToken", "The access token is invalid.")
        for m, pattern, op in COMPILED:
            match = pattern.match(path)
            if m == method and match:
                self._inject(op)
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

    def _new_operation(self, error: tuple[str, str] | None = None,
                       done: threading.Event | None = None) -> str:
        op = uuid.uuid4().hex
        self.operations[op] = Operation(time.time() + self.provision_delay_s, done, error)
        return op

    def _async_headers(self, op: str) -> dict[str, str]:
        return {"Azure-AsyncOperation": f"{self.endpoint}/operations/{op}"}

    def _location_headers(self, op: str) -> dict[str, str]:
        return {"Location": f"{self.endpoint}/operationResults/{op}"}

    def _finished(self, op: str) -> Operation:
        operation = self.operations.get(op)
        if operation is None:
            raise ArmError(404, "OperationNotFound", f"operation {op} is unknown")
        return operation

    def _operation(self, _: Any, op: str) -> tuple[int, Any, dict]:
        operation = self._finished(op)
        if time.time() < operation.done_at or (operation.done and not operation.done.is_set()):
            return 200, {"name": op, "status": "InProgress"}, {}
        if operation.error:
            code, message = operation.error
            return 200, {"name": op, "status": "Failed",
                         "error": {"code": code, "message": message}}, {}
        return 200, {"name": op, "status": "Succeeded"}, {}

    def _operation_result(self, _: Any, op: str) -> tuple[int, Any, dict]:
        operation = self._finished(op)
        if time.time() < operation.done_at or (operation.done and not operation.done.is_set()):
            return 202, None, self._location_headers(op)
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
                raise ArmError(409, "StandardCoresQuotaExceeded",
                               f"The request needs {cores:g} cores; {self._cores_in_use():g} "
                               f"of {self.core_limit:g} are in use in this region.")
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
        self.groups[key]["failed"] = error is not None
        op = self._new_operation(error)
        return 201, self._group_view(key, provisioning="Creating"), self._async_headers(op)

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
        current: dict[str, Any]
        if runtime.process is None:
            current = {"state": "Waiting", "detailStatus": "Pulling image"}
            group_state = "Pending"
        elif code is None and not runtime.stopped:
            current = {"state": "Running", "detailStatus": ""}
            group_state = "Running"
        else:
            current = {"state": "Terminated", "exitCode": code if code is not None else 143,
                       "detailStatus": "Completed" if code == 0 else "Error"}
            group_state = "Succeeded" if code == 0 else "Failed"
        props["containers"][0]["properties"]["instanceView"] = {
            "restartCount": 0, "currentState": current, "events": []}
        props["instanceView"] = {"state": group_state, "events": []}
        ip = props.get("ipAddress")
        if ip is not None and port is not None and group_state == "Running":
            ip["ip"] = "127.0.0.1"
            ip["ports"] = [{"port": port, "protocol": "TCP"}]
        done = time.time() >= self.operations_done_at(key)
        props["provisioningState"] = provisioning or (
            "Failed" if done and group.get("failed") else "Succeeded" if done else "Creating")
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
        op = self._new_operation(done=self._kill_later([runtime]))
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

    # ------------------------------------------------------------------ container apps jobs
    def _create_job(self, body: dict[str, Any], sub: str, rg: str,
                    name: str) -> tuple[int, Any, dict]:
        props = body.get("properties", {})
        if props.get("configuration", {}).get("triggerType") != "Manual":
            raise ArmError(400, "InvalidRequestContent", "triggerType must be Manual here")
        if not props.get("workloadProfileName"):
            raise ArmError(400, "WorkloadProfileNotFound", "no workload profile named")
        self.jobs[f"{rg.lower()}/{name}"] = {
            **body, "name": name, "created": time.time(),
            "id": f"/subscriptions/{sub}/resourceGroups/{rg}/providers/Microsoft.App/jobs/{name}"}
        op = self._new_operation()
        return 201, self._job_view(f"{rg.lower()}/{name}", "InProgress"), self._async_headers(op)

    def _job_view(self, key: str, provisioning: str | None = None) -> dict[str, Any]:
        job = self.jobs[key]
        props = json.loads(json.dumps(job.get("properties", {})))
        for secret in props.get("configuration", {}).get("secrets", []):
            secret.pop("value", None)          # ARM never returns secret values
        done = time.time() >= job["created"] + self.provision_delay_s
        props["provisioningState"] = provisioning or ("Succeeded" if done else "InProgress")
        return {"id": job["id"], "name": job["name"], "location": job.get("location"),
                "type": "Microsoft.App/jobs", "tags": job.get("tags", {}), "properties": props}

    def _job(self, rg: str, name: str) -> dict[str, Any]:
        job = self.jobs.get(f"{rg.lower()}/{name}")
        if job is None:
            raise ArmError(404, "ResourceNotFound", f"job '{name}' not found")
        return job

    def _get_job(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        self._job(rg, name)
        return 200, self._job_view(f"{rg.lower()}/{name}"), {}

    def _list_jobs(self, _: Any, sub: str, rg: str) -> tuple[int, Any, dict]:
        return 200, {"value": [self._job_view(k) for k in self.jobs
                               if k.startswith(rg.lower() + "/")]}, {}

    def _start_job(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        job = self._job(rg, name)
        props = job["properties"]
        secrets = {s["name"]: s.get("value", "") for s in props["configuration"].get("secrets", [])}
        container = props["template"]["containers"][0]
        env = {v["name"]: v["value"] if "value" in v else secrets[v["secretRef"]]
               for v in container.get("env", [])}
        execution = f"{name}-{uuid.uuid4().hex[:6]}"
        # a job's learner listens on the port the driver was told (learner_address)
        runtime = self._spawn(execution, env, container.get("command"),
                              int(env.get("MINIONS_PORT", "0")))
        self.executions.setdefault(f"{rg.lower()}/{name}", {})[execution] = runtime
        return 200, {"name": execution, "id": f"{job['id']}/executions/{execution}"}, {}

    def _execution_view(self, rg: str, name: str, exe: str, runtime: Runtime) -> dict[str, Any]:
        code = runtime.exit_code()
        status = ("Stopped" if runtime.stopped else "Running" if code is None
                  else "Succeeded" if code == 0 else "Failed")
        started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(runtime.started))
        return {"name": exe, "id": f"{self._job(rg, name)['id']}/executions/{exe}",
                "properties": {"status": status, "startTime": started}}

    def _get_execution(self, _: Any, sub: str, rg: str, name: str,
                       exe: str) -> tuple[int, Any, dict]:
        runtime = self.executions.get(f"{rg.lower()}/{name}", {}).get(exe)
        if runtime is None:
            raise ArmError(404, "ResourceNotFound", f"execution '{exe}' not found")
        return 200, self._execution_view(rg, name, exe, runtime), {}

    def _list_executions(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        self._job(rg, name)
        runs = self.executions.get(f"{rg.lower()}/{name}", {})
        return 200, {"value": [self._execution_view(rg, name, exe, runtime)
                               for exe, runtime in runs.items()]}, {}

    def _stop_execution(self, _: Any, sub: str, rg: str, name: str,
                        exe: str) -> tuple[int, Any, dict]:
        runtime = self.executions.get(f"{rg.lower()}/{name}", {}).get(exe)
        if runtime is None:
            raise ArmError(404, "ResourceNotFound", f"execution '{exe}' not found")
        op = self._new_operation(done=self._kill_later([runtime]))
        return 202, None, self._location_headers(op)

    def _delete_job(self, _: Any, sub: str, rg: str, name: str) -> tuple[int, Any, dict]:
        key = f"{rg.lower()}/{name}"
        if self.jobs.pop(key, None) is None:
            return 204, None, {}
        runtimes = list(self.executions.pop(key, {}).values())
        op = self._new_operation(done=self._kill_later(runtimes))
        return 202, None, self._location_headers(op)


def _handler(emulator: ArmEmulator) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:
            pass

        def _serve(self) -> None:
            length = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(length).decode() if length else ""
            path = self.path.split("?", 1)[0]
            try:
                status, payload, headers = emulator.handle(
                    self.command, path, body, self.headers.get("Authorization", ""))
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
