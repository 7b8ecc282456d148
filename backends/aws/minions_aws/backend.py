"""The AWS backend: each instance is an ECS task running the function image.

Actors run on Fargate (or Fargate Spot); the learner on Fargate CPU or, with
`learner = "gpu"`, as an ECS task on a capacity provider of GPU instances.
Every task is started with `startedBy` = the run id (StopTask drops a
task's tags; `startedBy` stays, so a run's tasks are always found by it),
tagged with the run id, role and expiry, on awsvpc networking in the
configured subnets and security group.

The four verbs of the backend interface: `place` is RunTask, 10 tasks a
call, returning at once; `observe` is one DescribeTasks round for all the
handles (100 a call, shared with every other thread observing at that
moment: watch.py); `stop` is StopTask; `find` is ListTasks by `startedBy`.
A Handle keeps the task ARN, cluster and capacity provider in `private`.

The task definition carries where the runtime listens
(`platform_environment`); the run's settings (`spec.environment`) reach the
task as container environment overrides of RunTask. Its token, TLS key and
certificate (`spec.secrets`) never do: each is a Secrets Manager secret
`minions/<run_id>/<name>` that the run's task definition revision names in
`containerDefinitions[].secrets`, so ECS reads it with the execution role
at task start and no DescribeTasks answer or task event carries it
(secrets.py, taskdef.py). `close()` deletes the run's secrets; `stop()`
deletes those of another run it leaves with no live task (`minions gc`),
and both sweep secrets whose run has no task or whose expiry is past.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
import time
import uuid
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

from minions.backend import (
    Backend,
    BackendContext,
    Check,
    Handle,
    InstanceState,
    LaunchSpec,
    Observation,
    PriceSheet,
    Resources,
)
from minions.errors import BackendError, ConfigError, LaunchError
from minions_aws import tasks
from minions_aws.api import THROTTLING_CODES, AwsApi, BotoCoreError, ClientError, error_code
from minions_aws.config import FARGATE_SPOT_VCPU_QUOTA, FARGATE_VCPU_QUOTA, AwsOptions
from minions_aws.fargate import fargate_size
from minions_aws.secrets import SecretStore, epoch
from minions_aws.taskdef import (
    CONTAINER,
    LOG_STREAM_PREFIX,
    TaskDefinitions,
    TaskShape,
    parse_family,
)
from minions_aws.watch import DescribeRounds, chunks, describe_all

RUN_TASK_LIMIT = 10
"""Tasks one RunTask call may start."""
OVERRIDES_LIMIT = 8192
"""Characters RunTask allows for all overrides together."""
_STARTED_BY = re.compile(r"^[A-Za-z0-9_/-]{1,128}$")
GONE = (InstanceState.STOPPED, InstanceState.FAILED)
log = logging.getLogger(__name__)

# What to do about each kind of RunTask failure, by a word of its reason.
FAILURE_FIXES = (
    ("Capacity is unavailable", "Fargate has no capacity for this size in these subnets' "
     "availability zones now: retry later, add subnets in more zones, or use "
     'capacity = "FARGATE" instead of Spot'),
    ("limit", "an account quota is reached: raise 'Fargate On-Demand vCPU resource count' "
     f"({FARGATE_VCPU_QUOTA}) or the Spot one ({FARGATE_SPOT_VCPU_QUOTA}) in Service Quotas, "
     "or run fewer actors (--max-actors)"),
    ("RESOURCE:", "no container instance of the capacity provider has that much CPU, "
     "memory or GPU free: let its managed scaling add instances, or ask for less"),
    ("ATTRIBUTE", "no container instance matches the task definition (architecture, GPU): "
     "check the capacity provider's instance type"),
    ("AGENT", "the container instance's ECS agent is disconnected: replace the instance"),
    ("MISSING", "the cluster or its capacity provider is missing: deploy infra/aws/minions.yaml"),
)


def failure_fix(reason: str) -> str:
    for word, fix in FAILURE_FIXES:
        if word.lower() in reason.lower():
            return fix
    return "see the reason above"


def _float(text: str | None) -> float | None:
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


class AwsBackend(Backend):
    name = "aws"
    serves_public = True

    def __init__(self, context: BackendContext) -> None:
        super().__init__(context)
        self.options = AwsOptions.from_mapping(context.options)
        self._api: AwsApi | None = None
        self._definitions: TaskDefinitions | None = None
        self._secrets: SecretStore | None = None
        self._placed = False
        """Whether this backend started a task (then close() also sweeps orphan secrets)."""
        self._rounds: dict[str, DescribeRounds] = {}
        self._ips: dict[str, str] = {}
        """IPs looked up once per task (a public IP, a GPU instance's), by task id."""
        self._final: dict[str, Observation] = {}
        """Observations of tasks ECS has stopped, by ARN: they never change again."""
        self._quota: tuple[float, str] | None = None
        self._lock = threading.Lock()
        self.interrupted: set[str] = set()
        """Ids of the tasks Fargate Spot interrupted (seen by observe or stop)."""

    # ------------------------------------------------------------------ plumbing
    @property
    def api(self) -> AwsApi:
        with self._lock:
            if self._api is None:
                self._api = AwsApi(self.options)
                self._definitions = TaskDefinitions(self._api, self.options)
                self._secrets = SecretStore(self._api)
            return self._api

    @property
    def definitions(self) -> TaskDefinitions:
        self.api  # noqa: B018 (builds the clients)
        assert self._definitions is not None
        return self._definitions

    @property
    def secrets(self) -> SecretStore:
        """The runs' secrets in Secrets Manager (secrets.py)."""
        self.api  # noqa: B018 (builds the clients)
        assert self._secrets is not None
        return self._secrets

    @property
    def interruptions(self) -> int:
        """How many of this backend's tasks Fargate Spot interrupted."""
        return len(self.interrupted)

    def _describe(self, cluster: str, arns: list[str]) -> dict[str, dict[str, Any]]:
        reply = self.api.call("ecs", "describe_tasks", cluster=cluster, tasks=arns,
                              include=["TAGS"])
        return {t["taskArn"]: t for t in reply.get("tasks", [])}

    def _rounds_of(self, cluster: str) -> DescribeRounds:
        with self._lock:
            if cluster not in self._rounds:
                self._rounds[cluster] = DescribeRounds(partial(self._describe, cluster),
                                                       self.options.poll_interval_s)
            return self._rounds[cluster]

    def _note_interruption(self, handle: Handle, task: dict[str, Any]) -> bool:
        if not tasks.interrupted(task):
            return False
        with self._lock:
            self.interrupted.add(handle.instance_id)
        return True

    @staticmethod
    def _arn(handle: Handle) -> str:
        arn = handle.private.get("task_arn")
        if not isinstance(arn, str) or not arn:
            raise BackendError(f"the handle of {handle.role} instance {handle.instance_id} "
                               "carries no task ARN: it was not placed by the aws backend")
        return arn

    def _cluster(self, handle: Handle) -> str:
        return str(handle.private.get("cluster") or self.options.cluster)

    # ------------------------------------------------------------------ sizes
    def _shape(self, spec: LaunchSpec) -> TaskShape:
        image = spec.image or (self.options.learner_image if spec.role == "learner" else "") \
            or self.options.image
        field = f"run.{spec.role}_vcpus / run.{spec.role}_memory_gb"
        if spec.role == "learner" and self.options.learner == "gpu":
            if spec.resources.gpus < 1:
                raise ConfigError("run.learner_gpus", f"is {spec.resources.gpus}, but "
                                  'backend.aws.learner = "gpu" runs the learner on GPUs',
                                  "pass --learner-gpus 1, or set learner = \"fargate\"")
            return TaskShape(spec.role, round(spec.resources.vcpus * 1024),
                             round(spec.resources.memory_gb * 1024), spec.resources.gpus, image)
        if spec.resources.gpus:
            raise ConfigError(f"run.{spec.role}_gpus", "Fargate has no GPUs",
                              'set backend.aws.learner = "gpu" for a GPU learner')
        size = fargate_size(spec.resources, field, self.options.sizing == "round_up")
        return TaskShape(spec.role, size.cpu_units, size.memory_mib, 0, image)

    def _capacity(self, shape: TaskShape) -> list[dict[str, Any]]:
        if shape.on_gpu_capacity:
            provider = self.options.gpu_capacity_provider
        elif shape.role == "actor":
            provider = self.options.capacity
        else:
            provider = "FARGATE"
        return [{"capacityProvider": provider, "weight": 1}]

    # ------------------------------------------------------------------ prices
    def price_sheet(self) -> PriceSheet:
        return self.options.price_sheet()

    def price_sheet_for(self, role: str) -> PriceSheet:
        """Actors on FARGATE_SPOT are billed at Spot rates; everything else on-demand."""
        spot = role == "actor" and self.options.capacity == "FARGATE_SPOT"
        return self.options.price_sheet(spot=spot)

    # ------------------------------------------------------------------ place
    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        missing = self.options.missing_for_launch()
        if missing:
            name, fix = missing[0]
            raise ConfigError(f"backend.aws.{name}", "is not set", f"set it to {fix}")
        groups: dict[tuple[Any, ...], list[LaunchSpec]] = {}
        for spec in specs:
            if not _STARTED_BY.match(spec.run_id):
                raise ConfigError("run.run_name", f"{spec.run_id!r} cannot be an ECS startedBy",
                                  "use up to 128 letters, digits, -, _ or /")
            shape = self._shape(spec)
            key = (spec.run_id, shape, tuple(sorted(spec.environment.items())),
                   tuple(sorted(spec.secrets.items())))
            groups.setdefault(key, []).append(spec)
        started: list[Handle] = []
        try:
            for (run_id, shape, _, _), group in groups.items():
                arn = self.definitions.arn(shape, self._secret_arns(group), run_id)
                for start in range(0, len(group), RUN_TASK_LIMIT):
                    batch = group[start:start + RUN_TASK_LIMIT]
                    started += self._run_batch(arn, shape, batch)
        except BaseException as exc:
            self._stop_quietly(started)
            if isinstance(exc, LaunchError | ConfigError):
                raise
            if isinstance(exc, ClientError | BotoCoreError):
                raise LaunchError(self._api_failure("RunTask", exc)) from exc
            raise
        return started

    def _secret_arns(self, group: list[LaunchSpec]) -> dict[str, str]:
        """The Secrets Manager ARNs of the group's secrets (one run, the same values)."""
        spec = group[0]
        if not spec.secrets:
            return {}
        self._placed = True
        try:
            return self.secrets.ensure(spec.run_id, spec.secrets,
                                       max(s.expires_at for s in group))
        except (ClientError, BotoCoreError) as exc:
            raise LaunchError(self._api_failure(
                f"storing the run's secrets (secretsmanager:CreateSecret of "
                f"minions/{spec.run_id}/*)", exc)) from exc

    def _run_batch(self, arn: str, shape: TaskShape, batch: list[LaunchSpec]) -> list[Handle]:
        """One RunTask call for specs that differ in nothing but their expiry. The
        overrides carry the plain settings only: the secrets are in the task definition."""
        spec = batch[0]
        values = dict(spec.environment)
        overrides = {"containerOverrides": [{
            "name": CONTAINER,
            "environment": [{"name": k, "value": v} for k, v in sorted(values.items())]}]}
        if len(json.dumps(overrides)) > OVERRIDES_LIMIT:
            raise LaunchError(f"the task's environment overrides exceed RunTask's "
                              f"{OVERRIDES_LIMIT} characters (names: {', '.join(sorted(values))})")
        placement: dict[str, Any] = {} if shape.on_gpu_capacity else {
            "networkConfiguration": {"awsvpcConfiguration": {
                "subnets": list(self.options.subnets),
                "securityGroups": [self.options.security_group],
                "assignPublicIp": "ENABLED" if self.options.assign_public_ip else "DISABLED"}}}
        expires = max(s.expires_at for s in batch)
        tags = [{"key": "minions:run", "value": spec.run_id},
                {"key": "minions:role", "value": spec.role},
                {"key": "minions:expires-at", "value": str(int(expires))}]
        requested_at = time.time()
        reply = self.api.run_task(
            len(batch), cluster=self.options.cluster, taskDefinition=arn,
            startedBy=spec.run_id, tags=tags, overrides=overrides,
            capacityProviderStrategy=self._capacity(shape), clientToken=uuid.uuid4().hex,
            **placement)
        # what Fargate bills: the task's size (the same as asked for, unless rounded up)
        billed = Resources(shape.cpu_units / 1024, shape.memory_mib / 1024, shape.gpus,
                           spec.resources.gpu_type)
        handles = [self._handle(task, s.run_id, s.role, billed, requested_at, s.expires_at)
                   for task, s in zip(reply.get("tasks", []), batch, strict=False)]
        failures = reply.get("failures") or []
        if failures or len(handles) != len(batch):
            self._stop_quietly(handles)
            reasons = sorted({str(f.get("reason", "unknown")) + (
                f" ({f['detail']})" if f.get("detail") else "") for f in failures})
            reason = "; ".join(reasons) or f"{len(handles)} tasks started of {len(batch)}"
            raise LaunchError(f"RunTask could not start {len(batch) - len(handles)} of "
                              f"{len(batch)} {spec.role} tasks in cluster "
                              f"{self.options.cluster}: {reason}. Fix: {failure_fix(reason)}")
        return handles

    def _handle(self, task: dict[str, Any], run_id: str, role: str, resources: Resources,
                requested_at: float, expires_at: float | None) -> Handle:
        arn = str(task["taskArn"])
        return Handle(tasks.task_id(arn), run_id, role, resources, requested_at, expires_at,
                      {"task_arn": arn, "cluster": self.options.cluster,
                       "capacity": str(task.get("capacityProviderName") or "")})

    def _api_failure(self, what: str, exc: BaseException) -> str:
        code = error_code(exc)
        fixes = {
            "ClusterNotFoundException": f"create the cluster {self.options.cluster!r}: deploy "
                                        "infra/aws/minions.yaml, or set backend.aws.cluster",
            "AccessDeniedException": "the credentials may not do this: use a role with the "
                                     "policy in infra/aws/README.md",
            "InvalidParameterException": "check the subnets, security group, image and roles "
                                         "(`minions doctor --backend aws`)",
            "UnrecognizedClientException": "the credentials are not valid: refresh them",
            "ExpiredTokenException": "the session credentials expired: refresh them",
        }
        retried = sum(self.api.retries.values())
        throttled = code in THROTTLING_CODES
        return (f"{what} failed: {exc}"
                + (f" (after {retried} throttled or transient retries)" if throttled else "")
                + f". Fix: {fixes.get(code, 'run `minions doctor --backend aws`')}")

    # ------------------------------------------------------------------ observe
    def observe(self, handles: Sequence[Handle]) -> list[Observation]:
        """One DescribeTasks round for every handle not known stopped (100 a call), then
        the addresses of those running that have none in their description yet (one
        DescribeNetworkInterfaces, or container instance lookup, for all of them)."""
        with self._lock:
            final = {h.instance_id: self._final.get(self._arn(h)) for h in handles}
        by_cluster: dict[str, list[str]] = {}
        for h in handles:
            if final[h.instance_id] is None:
                by_cluster.setdefault(self._cluster(h), []).append(self._arn(h))
        described: dict[str, dict[str, Any]] = {}
        try:
            for cluster, arns in by_cluster.items():
                described.update(self._rounds_of(cluster).describe(arns))
            running = [t for t in described.values()
                       if tasks.state_of(t) is InstanceState.RUNNING]
            addresses = self._addresses(running)
        except (ClientError, BotoCoreError) as exc:
            raise BackendError(self._api_failure("DescribeTasks", exc)) from exc
        out = []
        for h in handles:
            seen = final[h.instance_id]
            if seen is None:
                task = described[self._arn(h)]
                seen = self._observation(h, task, addresses.get(h.instance_id))
            out.append(seen)
        return out

    def _observation(self, handle: Handle, task: dict[str, Any], address: str | None
                     ) -> Observation:
        state = tasks.state_of(task)
        private = not self.options.assign_public_ip and not task.get("containerInstanceArn")
        if state is InstanceState.PENDING and private:
            return Observation(state, reason=f"ECS task {task.get('lastStatus')}: "
                               f"{tasks.STILL_PENDING}")
        if state not in GONE:
            return Observation(state, address if state is InstanceState.RUNNING else None)
        interrupted = self._note_interruption(handle, task)
        reason = tasks.stop_description(task)
        if private and tasks.pull_failed(task):
            reason += f". {tasks.NO_PUBLIC_IP}"
        if task.get("stoppedReason") != tasks.STOPPED_BY_US:  # its log says why it ended
            reason += f"; its log ends:\n{self._logs(handle)}"
        seen = Observation(state, reason=f"ECS task stopped: {reason}", interrupted=interrupted)
        if task.get("lastStatus") == "STOPPED":
            with self._lock:
                self._final[self._arn(handle)] = seen
        return seen

    def _addresses(self, running: list[dict[str, Any]]) -> dict[str, str]:
        """host:port of each running task's runtime, by task id, for those whose network
        interface (or instance) has an IP yet."""
        port = self.options.port
        out: dict[str, str] = {}
        by_eni: dict[str, str] = {}
        by_instance: dict[str, list[str]] = {}
        for task in running:
            tid = tasks.task_id(str(task["taskArn"]))
            if self.options.address_dir is not None:
                with contextlib.suppress(OSError):
                    text = (Path(self.options.address_dir) / tid).read_text().strip()
                    if text:
                        out[tid] = text
                continue
            with self._lock:
                known = self._ips.get(tid)
            eni = tasks.eni_detail(task, "networkInterfaceId")
            if known:
                out[tid] = f"{known}:{port}"
            elif task.get("containerInstanceArn") and not eni:   # host network (GPU)
                by_instance.setdefault(str(task["containerInstanceArn"]), []).append(tid)
            elif self.options.assign_public_ip:
                if eni:
                    by_eni[eni] = tid
            else:
                ip = tasks.eni_detail(task, "privateIPv4Address")
                if ip:
                    out[tid] = f"{ip}:{port}"
        found = {**self._public_ips(by_eni), **self._instance_ips(by_instance)}
        with self._lock:
            self._ips.update(found)
        return out | {tid: f"{ip}:{port}" for tid, ip in found.items()}

    def _public_ips(self, by_eni: dict[str, str]) -> dict[str, str]:
        """The public IPs of these network interfaces, by task id (those that have one)."""
        out: dict[str, str] = {}
        for chunk in chunks(sorted(by_eni)):
            reply = self.api.call("ec2", "describe_network_interfaces", Filters=[
                {"Name": "network-interface-id", "Values": chunk}])
            for interface in reply.get("NetworkInterfaces", []):
                ip = (interface.get("Association") or {}).get("PublicIp")
                tid = by_eni.get(str(interface.get("NetworkInterfaceId")))
                if ip and tid:
                    out[tid] = str(ip)
        return out

    def _instance_ips(self, by_instance: dict[str, list[str]]) -> dict[str, str]:
        """The IPs of the EC2 instances host-network tasks run on (public if they have
        one and assign_public_ip is set), by task id."""
        out: dict[str, str] = {}
        for chunk in chunks(sorted(by_instance)):
            reply = self.api.call("ecs", "describe_container_instances",
                                  cluster=self.options.cluster, containerInstances=chunk)
            ec2_of = {str(c["ec2InstanceId"]): str(c["containerInstanceArn"])
                      for c in reply.get("containerInstances", [])}
            if not ec2_of:
                continue
            found = self.api.call("ec2", "describe_instances", Filters=[
                {"Name": "instance-id", "Values": sorted(ec2_of)}])
            for reservation in found.get("Reservations", []):
                for ec2 in reservation.get("Instances", []):
                    ip = ec2.get("PublicIpAddress") if self.options.assign_public_ip else None
                    ip = ip or ec2.get("PrivateIpAddress")
                    container_instance = ec2_of.get(str(ec2.get("InstanceId")))
                    if ip and container_instance:
                        out.update({tid: str(ip) for tid in by_instance[container_instance]})
        return out

    def _logs(self, handle: Handle) -> str:
        """The end of the task's CloudWatch log, or why there is none."""
        if not self.options.log_group:
            return "(no log group configured)"
        stream = f"{LOG_STREAM_PREFIX}/{CONTAINER}/{handle.instance_id}"
        try:
            reply = self.api.call("logs", "get_log_events", logGroupName=self.options.log_group,
                                  logStreamName=stream, limit=30, startFromHead=False)
        except (ClientError, BotoCoreError) as exc:
            return f"(no log stream {stream}: {error_code(exc) or exc})"
        lines = [str(e.get("message", "")).rstrip() for e in reply.get("events", [])]
        return "\n".join(lines)[-1500:] or f"(log stream {stream} is empty)"

    # ------------------------------------------------------------------ stop
    def stop(self, handles: Sequence[Handle]) -> None:
        by_arn = {self._arn(h): h for h in handles}
        if not by_arn:
            return
        errors: list[str] = []
        live: list[tuple[str, str]] = []
        by_cluster: dict[str, list[str]] = {}
        for arn, h in by_arn.items():
            by_cluster.setdefault(self._cluster(h), []).append(arn)
        for cluster, arns in by_cluster.items():
            try:
                described = describe_all(partial(self._describe, cluster), arns)
            except (ClientError, BotoCoreError) as exc:
                errors.append(self._api_failure("DescribeTasks", exc))
                described = {}        # stop every one of them then, blind
            for arn in arns:
                task = described.get(arn)
                if task is not None:
                    self._note_interruption(by_arn[arn], task)
                if task is None or task.get("desiredStatus") != "STOPPED":
                    live.append((cluster, arn))

        def stop(target: tuple[str, str]) -> None:
            cluster, arn = target
            try:
                self.api.call("ecs", "stop_task", cluster=cluster, task=arn,
                              reason=tasks.STOPPED_BY_US)
            except (ClientError, BotoCoreError) as exc:
                if "not found" not in str(exc).lower():
                    errors.append(self._api_failure("StopTask", exc))

        if live:
            with ThreadPoolExecutor(max_workers=min(8, len(live))) as pool:
                list(pool.map(stop, live))
        stop_errors = [e for e in errors if e.startswith("StopTask")]
        if stop_errors:
            raise BackendError(f"{len(stop_errors)} tasks could not be stopped: "
                               f"{stop_errors[0]}")
        # another run's tasks (gc, or the sweep of expired ones at a run's start): its
        # secrets go once it has no live task; this backend's own runs' go in close()
        foreign = {h.run_id for h in by_arn.values()} - self.secrets.owned
        if foreign:
            self._sweep_secrets(foreign)

    def _sweep_secrets(self, stopped: set[str]) -> None:
        """Delete the secrets of runs with no live task (those just stopped at once), or
        past their expiry; never this backend's own runs' (close() deletes those)."""
        try:
            self.secrets.sweep(lambda run_id: bool(self.find(run_id)), stopped,
                               keep=self.secrets.owned)
        except (ClientError, BotoCoreError) as exc:
            raise BackendError(self._api_failure(
                "deleting leftover secrets (secretsmanager:ListSecrets / DeleteSecret)",
                exc)) from exc

    def _stop_quietly(self, handles: Sequence[Handle]) -> None:
        """Stop what a failed placement started; the placement's own error is what matters."""
        with contextlib.suppress(BackendError, ClientError, BotoCoreError):
            self.stop(handles)

    # ------------------------------------------------------------------ find
    def find(self, run_id: str | None = None) -> list[Handle]:
        arns: list[str] = []
        cluster = self.options.cluster
        # One filter only. ECS: "When you specify startedBy as the filter, it must be the
        # only filter that you use" (botocore data/ecs/2014-11-13/service-2.json,
        # ListTasksRequest.startedBy; https://docs.aws.amazon.com/AmazonECS/latest/APIReference/API_ListTasks.html),
        # and desiredStatus defaults to RUNNING, which covers tasks still starting:
        # desiredStatus PENDING "doesn't return any results" (ListTasksRequest.desiredStatus).
        params: dict[str, Any] = {"cluster": cluster}
        if run_id:
            params["startedBy"] = run_id
        else:
            params["desiredStatus"] = "RUNNING"
        try:
            while True:
                reply = self.api.call("ecs", "list_tasks", **params)
                arns += [a for a in reply.get("taskArns", []) if a not in arns]
                if not reply.get("nextToken"):
                    break
                params["nextToken"] = reply["nextToken"]
            described = describe_all(partial(self._describe, cluster), arns)
        except (ClientError, BotoCoreError) as exc:
            raise BackendError(self._api_failure("ListTasks", exc)) from exc
        found = []
        for arn, task in described.items():
            family = tasks.family_of(task)
            shape = parse_family(family)
            started_by = str(task.get("startedBy") or "")
            if shape is None or not started_by or not family.startswith(
                    self.options.family_prefix + "-"):
                continue        # not a minions task (another family, or a service's)
            if tasks.state_of(task) in GONE:
                continue
            found.append(Handle(
                instance_id=tasks.task_id(arn), run_id=started_by,
                role=tasks.tag(task, "minions:role") or shape.role,
                resources=Resources(shape.cpu_units / 1024, shape.memory_mib / 1024,
                                    shape.gpus),
                requested_at=epoch(task.get("createdAt")) or time.time(),
                expires_at=_float(tasks.tag(task, "minions:expires-at")),
                private={"task_arn": arn, "cluster": cluster,
                         "capacity": str(task.get("capacityProviderName") or "")}))
        return found

    # ------------------------------------------------------------------ limits
    def vcpu_quota(self) -> tuple[float, str]:
        """The actors' Fargate vCPU quota and where the number came from."""
        if self._quota is not None:
            return self._quota
        code = FARGATE_SPOT_VCPU_QUOTA if self.options.capacity == "FARGATE_SPOT" \
            else FARGATE_VCPU_QUOTA
        quota: tuple[float, str] | None = None
        for operation in ("get_service_quota", "get_aws_default_service_quota"):
            try:
                reply = self.api.call("service-quotas", operation, ServiceCode="fargate",
                                      QuotaCode=code)
                quota = (float(reply["Quota"]["Value"]), f"Service Quotas {code}")
                break
            except (ClientError, BotoCoreError, KeyError):
                continue
        if quota is None:
            quota = (float(self.options.vcpu_quota),
                     f"backend.aws.vcpu_quota (Service Quotas {code} could not be read)")
        self._quota = quota
        return quota

    def billed_resources(self, resources: Resources) -> Resources:
        if resources.gpus:
            return resources  # a GPU task is billed as its EC2 capacity, sized as asked
        size = fargate_size(resources, "resources", self.options.sizing == "round_up")
        return Resources(size.vcpus, size.memory_gb, 0, resources.gpu_type)

    def max_instances(self, resources: Resources) -> int | None:
        size = fargate_size(resources, "resources", self.options.sizing == "round_up")
        quota, _ = self.vcpu_quota()
        return int(quota // size.vcpus + 1e-9)

    def doctor(self) -> list[Check]:
        from minions_aws.doctor import run_checks

        return run_checks(self)

    def close(self) -> None:
        """Delete the secrets of the runs this backend placed (the core stopped their tasks
        before), sweep orphan secrets when it placed anything, and close the clients."""
        try:
            if self._secrets is not None and (self._placed or self._secrets.owned):
                owned = self._secrets.owned
                try:
                    self._secrets.delete_runs(owned)
                    self._sweep_secrets(set())
                except (ClientError, BotoCoreError, BackendError) as exc:
                    log.warning("the secrets of run(s) %s were not all deleted: %s. Fix: "
                                "`minions gc --backend aws --all` deletes them",
                                ", ".join(sorted(owned)), error_code(exc) or exc)
        finally:
            with self._lock:
                if self._api is not None:
                    self._api.close()
