"""An AWS account on 127.0.0.1 for the AWS backend's tests.

Three parts, all real HTTP and real processes:

- `MotoAws`: moto in server mode (`ThreadedMotoServer`), seeded with what
  infra/aws/minions.yaml creates (VPC, subnet, security group, cluster with
  FARGATE and FARGATE_SPOT, roles, ECR image, log group). ECS task state
  progression is manual, so a task stays RUNNING until it is stopped.
- `DataPlane`: what Fargate does with a task. For every task moto starts it
  runs a real `python -m minions.runtime` on 127.0.0.1 with the task's
  environment (task definition plus RunTask overrides), writes its address
  where the backend's `address_dir` hook reads it, stops the process when the
  task stops, marks the task stopped when the process exits by itself, and
  puts the process's output in the task's CloudWatch log stream.
- `FaultProxy`: an HTTP proxy in front of moto that injects what moto does
  not do: throttling, RunTask `failures[]` (capacity), the Spot interruption
  stop code, and a Fargate vCPU quota in Service Quotas.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import boto3
from moto.server import ThreadedMotoServer

from minions.backend import BackendContext
from minions_aws import AwsBackend

REGION = "us-east-1"
ACCOUNT = "123456789012"
CLUSTER = "minions-test"
REPOSITORY = "minions"
IMAGE = f"{ACCOUNT}.dkr.ecr.{REGION}.amazonaws.com/{REPOSITORY}:test"
LOG_GROUP = "/minions/functions"
PORT = 50051
CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
               "AWS_SESSION_TOKEN": "testing", "AWS_DEFAULT_REGION": REGION,
               "AWS_REGION": REGION}
ENDPOINTS = ("ecr.api", "ecr.dkr", "logs", "secretsmanager")
"""Interface endpoints of the seeded VPC (besides the S3 gateway)."""
SPOT_REASON = "Your Spot Task was interrupted."
EXITED_REASON = "Essential container in task exited"
TRUST = json.dumps({"Version": "2012-10-17", "Statement": [{
    "Effect": "Allow", "Principal": {"Service": "ecs-tasks.amazonaws.com"},
    "Action": "sts:AssumeRole"}]})


def client(url: str, service: str) -> Any:
    return boto3.client(service, endpoint_url=url, region_name=REGION,
                        aws_access_key_id="testing", aws_secret_access_key="testing")


# ----------------------------------------------------------------------------- moto
@dataclass
class Account:
    """What the stack would have made: the values of [backend.aws]."""

    subnet: str
    security_group: str
    execution_role_arn: str
    task_role_arn: str


class MotoAws:
    def __init__(self) -> None:
        logging.getLogger("werkzeug").setLevel(logging.WARNING)   # one line per request
        self.server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        self.server.start()
        host, port = self.server.get_host_and_port()
        self.url = f"http://{host}:{port}"
        self._post("/moto-api/state-manager/set-transition",
                   {"model_name": "ecs::task",
                    "transition": {"progression": "manual", "times": 10**9}})
        self.account = self._seed()

    def _post(self, path: str, body: dict[str, Any]) -> None:
        request = urllib.request.Request(self.url + path, data=json.dumps(body).encode(),
                                         method="POST")
        with urllib.request.urlopen(request, timeout=10) as reply:
            reply.read()

    def client(self, service: str) -> Any:
        return client(self.url, service)

    def _seed(self) -> Account:
        ec2, ecs, iam = self.client("ec2"), self.client("ecs"), self.client("iam")
        vpc = ec2.create_vpc(CidrBlock="10.0.0.0/16")["Vpc"]["VpcId"]
        subnet = ec2.create_subnet(VpcId=vpc, CidrBlock="10.0.1.0/24")["Subnet"]["SubnetId"]
        # tasks get no public IP here (assign_public_ip = false): the subnet is private, with
        # the VPC endpoints of infra/aws/minions.yaml's PrivateSubnets=endpoints
        routes = ec2.create_route_table(VpcId=vpc)["RouteTable"]["RouteTableId"]
        ec2.associate_route_table(RouteTableId=routes, SubnetId=subnet)
        ec2.create_vpc_endpoint(VpcId=vpc, ServiceName=f"com.amazonaws.{REGION}.s3",
                                VpcEndpointType="Gateway", RouteTableIds=[routes])
        for service in ENDPOINTS:
            ec2.create_vpc_endpoint(VpcId=vpc, ServiceName=f"com.amazonaws.{REGION}.{service}",
                                    VpcEndpointType="Interface", SubnetIds=[subnet],
                                    PrivateDnsEnabled=True)
        group = ec2.create_security_group(GroupName="minions-functions",
                                          Description="gRPC from the driver", VpcId=vpc)
        ec2.authorize_security_group_ingress(
            GroupId=group["GroupId"], IpPermissions=[{
                "IpProtocol": "tcp", "FromPort": PORT, "ToPort": PORT,
                "IpRanges": [{"CidrIp": "127.0.0.1/32"}]}])
        ecs.create_cluster(clusterName=CLUSTER, capacityProviders=["FARGATE", "FARGATE_SPOT"])
        roles = [iam.create_role(RoleName=name, AssumeRolePolicyDocument=TRUST)["Role"]["Arn"]
                 for name in ("minions-execution", "minions-task")]
        ecr = self.client("ecr")
        ecr.create_repository(repositoryName=REPOSITORY)
        manifest = json.dumps({"schemaVersion": 2, "mediaType":
                               "application/vnd.docker.distribution.manifest.v2+json",
                               "config": {"digest": "sha256:" + "0" * 64, "size": 1},
                               "layers": []})
        ecr.put_image(repositoryName=REPOSITORY, imageManifest=manifest, imageTag="test")
        self.client("logs").create_log_group(logGroupName=LOG_GROUP)
        return Account(subnet, group["GroupId"], roles[0], roles[1])

    def add_vpc(self, cidr: str, nat: bool = False) -> str:
        """A subnet of a new VPC with no VPC endpoints: a NAT gateway's default route when
        `nat`, else only the local route (its tasks could not pull an image privately)."""
        ec2 = self.client("ec2")
        vpc = ec2.create_vpc(CidrBlock=cidr)["Vpc"]["VpcId"]
        subnet = ec2.create_subnet(VpcId=vpc, CidrBlock=cidr.replace("/16", "/24"))
        subnet_id = subnet["Subnet"]["SubnetId"]
        if nat:
            routes = ec2.create_route_table(VpcId=vpc)["RouteTable"]["RouteTableId"]
            ec2.associate_route_table(RouteTableId=routes, SubnetId=subnet_id)
            address = ec2.allocate_address(Domain="vpc")["AllocationId"]
            gateway = ec2.create_nat_gateway(SubnetId=subnet_id, AllocationId=address)
            ec2.create_route(RouteTableId=routes, DestinationCidrBlock="0.0.0.0/0",
                             NatGatewayId=gateway["NatGateway"]["NatGatewayId"])
        return subnet_id

    def add_gpu_capacity(self, name: str = "minions-gpu") -> str:
        """A GPU instance registered with the cluster, behind an EC2 capacity provider."""
        ec2, ecs = self.client("ec2"), self.client("ecs")
        instance = ec2.run_instances(ImageId="ami-12c6146b", MinCount=1, MaxCount=1,
                                     InstanceType="g4dn.xlarge")["Instances"][0]
        ecs.register_container_instance(cluster=CLUSTER, instanceIdentityDocument=json.dumps(
            {"instanceId": instance["InstanceId"], "region": REGION}))
        group = (f"arn:aws:autoscaling:{REGION}:{ACCOUNT}:autoScalingGroup:"
                 f"00000000-0000-0000-0000-000000000000:autoScalingGroupName/{name}")
        ecs.create_capacity_provider(name=name, autoScalingGroupProvider={
            "autoScalingGroupArn": group})
        ecs.put_cluster_capacity_providers(
            cluster=CLUSTER, capacityProviders=["FARGATE", "FARGATE_SPOT", name],
            defaultCapacityProviderStrategy=[{"capacityProvider": "FARGATE", "weight": 1}])
        return name

    def running_tasks(self, started_by: str | None = None) -> list[str]:
        """Tasks whose desired status is RUNNING (of one `startedBy`): listed by status and
        filtered by describing them, since ECS takes startedBy only as the sole filter."""
        ecs = self.client("ecs")
        arns = list(ecs.list_tasks(cluster=CLUSTER, desiredStatus="RUNNING")["taskArns"])
        if not started_by or not arns:
            return arns
        found = []
        for chunk in (arns[i:i + 100] for i in range(0, len(arns), 100)):
            found += [t["taskArn"] for t in ecs.describe_tasks(cluster=CLUSTER,
                                                               tasks=chunk)["tasks"]
                      if t.get("startedBy") == started_by]
        return found

    def interrupt(self, task_arn: str) -> None:
        """What Fargate Spot does when it takes capacity back (moto has no stop code)."""
        self.client("ecs").stop_task(cluster=CLUSTER, task=task_arn, reason=SPOT_REASON)

    def stop(self) -> None:
        self.server.stop()


# ----------------------------------------------------------------------------- data plane
@dataclass
class Container:
    task_arn: str
    role: str
    process: subprocess.Popen[bytes]
    log_path: Path
    port_path: Path
    stop_sent: float | None = None
    logged: bool = False


class DataPlane:
    """Runs a real runtime process for every RUNNING task of the cluster."""

    def __init__(self, moto: MotoAws, root: Path, interval_s: float = 0.05) -> None:
        self.moto = moto
        self.root = root
        self.address_dir = root / "addresses"
        self.address_dir.mkdir(parents=True, exist_ok=True)
        (root / "containers").mkdir(exist_ok=True)
        self.interval_s = interval_s
        self.kill_after_s = 5.0
        """Seconds from SIGTERM to SIGKILL when a task stops (ECS's stopTimeout, scaled down)."""
        self.paused = False
        """While paused, new tasks get no process (for tests of the control plane only)."""
        self.containers: dict[str, Container] = {}
        self.skipped: set[str] = set()
        self.started: Counter[str] = Counter()
        self._ecs = moto.client("ecs")
        self._logs = moto.client("logs")
        self._secrets = moto.client("secretsmanager")
        self.environments: dict[str, dict[str, str]] = {}
        """The environment each task's runtime got, secrets resolved (for tests)."""
        self._definitions: dict[str, dict[str, Any]] = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="data-plane", daemon=True)
        self._thread.start()

    # -- the loop
    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            with contextlib.suppress(Exception):   # moto restarting, a task racing: next tick
                self.tick()

    def tick(self) -> None:
        arns: list[str] = []
        params: dict[str, Any] = {"cluster": CLUSTER, "desiredStatus": "RUNNING"}
        while True:
            reply = self._ecs.list_tasks(**params)
            arns += reply["taskArns"]
            if not reply.get("nextToken"):
                break
            params["nextToken"] = reply["nextToken"]
        running = set(arns)
        with self._lock:
            new = [a for a in arns if a not in self.containers and a not in self.skipped]
        if new and self.paused:
            self.skipped.update(new)
        elif new:
            for chunk in (new[i:i + 100] for i in range(0, len(new), 100)):
                for task in self._ecs.describe_tasks(cluster=CLUSTER, tasks=chunk)["tasks"]:
                    self._start(task)
        with self._lock:
            containers = list(self.containers.values())
        for c in containers:
            self._publish_address(c)
            code = c.process.poll()
            if c.task_arn not in running and code is None:
                self._signal(c)
            elif code is not None and not c.logged:
                c.logged = True
                self._upload_log(c)
                if c.task_arn in running:    # the essential container exited by itself
                    self._ecs.stop_task(cluster=CLUSTER, task=c.task_arn,
                                        reason=f"{EXITED_REASON} (exit code {code})")
                (self.address_dir / task_id(c.task_arn)).unlink(missing_ok=True)

    def _environment(self, task: dict[str, Any]) -> dict[str, str]:
        arn = task["taskDefinitionArn"]
        if arn not in self._definitions:
            self._definitions[arn] = self._ecs.describe_task_definition(
                taskDefinition=arn)["taskDefinition"]
        container = self._definitions[arn]["containerDefinitions"][0]
        env = {e["name"]: e["value"] for e in container.get("environment", [])}
        for override in (task.get("overrides") or {}).get("containerOverrides", []):
            if override.get("name") == container["name"]:
                env.update({e["name"]: e["value"] for e in override.get("environment", [])})
        # what the ECS agent does at task start with the execution role: each of the
        # container's `secrets` (botocore ecs service-2.json, shape `Secret`) read from
        # Secrets Manager into the environment; a secret it cannot read fails the task
        for secret in container.get("secrets", []):
            try:
                value = self._secrets.get_secret_value(SecretId=secret["valueFrom"])
            except Exception as exc:   # botocore's ClientError, any code
                raise SecretUnavailable(
                    f"{SECRETS_REASON}: failed to fetch secret {secret['valueFrom']} from "
                    f"secrets manager: {exc}") from exc
            env[secret["name"]] = value["SecretString"]
        return env

    def _start(self, task: dict[str, Any]) -> None:
        arn = task["taskArn"]
        tid = task_id(arn)
        folder = self.root / "containers"
        env = {k: v for k, v in os.environ.items() if not k.startswith(("MINIONS_", "AWS_"))}
        try:
            env.update(self._environment(task))
        except SecretUnavailable as exc:
            with self._lock:
                self.skipped.add(arn)
            self._ecs.stop_task(cluster=CLUSTER, task=arn, reason=str(exc)[:1024])
            return
        with self._lock:
            self.environments[arn] = dict(env)
        port_path = folder / f"{tid}.port"
        env.update({"MINIONS_HOST": "127.0.0.1", "MINIONS_PORT": "0",
                    "MINIONS_PORT_FILE": str(port_path), "MINIONS_INSTANCE_ID": tid})
        log_path = folder / f"{tid}.log"
        with log_path.open("ab") as log:
            process = subprocess.Popen(
                [sys.executable, "-m", "minions.runtime", "--instance-id", tid], env=env,
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, close_fds=True)
        with self._lock:
            self.containers[arn] = Container(arn, env.get("MINIONS_ROLE", "?"), process,
                                             log_path, port_path)
            self.started[env.get("MINIONS_ROLE", "?")] += 1

    def _publish_address(self, c: Container) -> None:
        target = self.address_dir / task_id(c.task_arn)
        if target.exists() or c.process.poll() is not None or not c.port_path.exists():
            return
        port = c.port_path.read_text().strip()
        if port:
            tmp = target.with_suffix(".tmp")
            tmp.write_text(f"127.0.0.1:{port}")
            os.replace(tmp, target)

    def _signal(self, c: Container) -> None:
        """SIGTERM when the task stops (as ECS does), SIGKILL after its stop timeout."""
        now = time.monotonic()
        if c.stop_sent is None:
            c.stop_sent = now
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.process.pid, signal.SIGTERM)
        elif now - c.stop_sent > self.kill_after_s:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.process.pid, signal.SIGKILL)

    def _upload_log(self, c: Container) -> None:
        lines = c.log_path.read_text(errors="replace").splitlines()[-50:] or ["(no output)"]
        stream = f"minions/runtime/{task_id(c.task_arn)}"
        with contextlib.suppress(Exception):
            self._logs.create_log_stream(logGroupName=LOG_GROUP, logStreamName=stream)
            stamp = int(time.time() * 1000)
            self._logs.put_log_events(logGroupName=LOG_GROUP, logStreamName=stream,
                                      logEvents=[{"timestamp": stamp, "message": line}
                                                 for line in lines])

    # -- what tests ask
    def live(self) -> list[str]:
        """Task ARNs whose runtime process is still alive."""
        with self._lock:
            return [a for a, c in self.containers.items() if c.process.poll() is None]

    def wait_quiet(self, timeout_s: float = 15.0) -> list[str]:
        """Wait until no runtime process is alive; return those still alive at the timeout."""
        deadline = time.monotonic() + timeout_s
        while self.live() and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.live()

    def serving(self, role: str) -> list[str]:
        """Task ARNs of `role` whose runtime has published its address."""
        with self._lock:
            return sorted(a for a, c in self.containers.items() if c.role == role
                          and (self.address_dir / task_id(a)).exists())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for c in list(self.containers.values()):
            if c.process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.process.pid, signal.SIGKILL)
                c.process.wait(timeout=5)


def task_id(task_arn: str) -> str:
    return task_arn.rsplit("/", 1)[-1]


SECRETS_REASON = ("ResourceInitializationError: unable to pull secrets or registry auth: "
                  "execution resource retrieval failed: unable to retrieve secret from asm")
"""ECS's stoppedReason when the agent cannot read a task's secret
(https://docs.aws.amazon.com/AmazonECS/latest/developerguide/stopped-task-error-codes.html)."""


class SecretUnavailable(Exception):
    """A task's secret the execution role cannot read: the task fails to start."""


# ----------------------------------------------------------------------------- faults
THROTTLE = "throttle"
CAPACITY = "capacity"
DENIED = "denied"
PASS = "pass"
LIST_TASKS_FILTERS = ("containerInstance", "family", "serviceName", "launchType",
                      "desiredStatus")
PULL_FAILURES = ("CannotPullContainerError", "ResourceInitializationError")
"""How ECS's stoppedReason starts when a task could not pull its image or secrets
(https://docs.aws.amazon.com/AmazonECS/latest/developerguide/stopped-task-error-codes.html):
stop code TaskFailedToStart."""
CAPACITY_REASON = ("Capacity is unavailable at this time. Please try again later or in a "
                   "different availability zone")


@dataclass
class FaultPlan:
    """What the proxy does to the next calls of each operation (then it passes them)."""

    actions: dict[str, deque[str]] = field(default_factory=dict)
    calls: Counter[str] = field(default_factory=Counter)
    bodies: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    quota: float | None = None
    """A Fargate vCPU quota for GetServiceQuota to answer (moto knows none)."""

    def inject(self, operation: str, *actions: str) -> None:
        self.actions.setdefault(operation, deque()).extend(actions)

    def next(self, operation: str) -> str:
        queue = self.actions.get(operation)
        return queue.popleft() if queue else PASS

    def clear(self) -> None:
        self.actions.clear()
        self.calls.clear()
        self.bodies.clear()
        self.quota = None


class FaultProxy:
    """127.0.0.1 HTTP proxy to moto that injects AWS behaviour moto lacks."""

    def __init__(self, upstream: str) -> None:
        self.upstream = upstream.removeprefix("http://")
        self.plan = FaultPlan()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:
                pass

            def do_GET(self) -> None:
                proxy.handle(self, "GET")

            def do_POST(self) -> None:
                proxy.handle(self, "POST")

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def handle(self, request: BaseHTTPRequestHandler, method: str) -> None:
        length = int(request.headers.get("Content-Length") or 0)
        body = request.rfile.read(length) if length else b""
        operation = (request.headers.get("X-Amz-Target") or "").rsplit(".", 1)[-1]
        plan = self.plan
        plan.calls[operation] += 1
        if operation == "RunTask":
            plan.bodies.setdefault(operation, []).append(json.loads(body))
        action = plan.next(operation)
        if action == THROTTLE:
            return self._reply(request, 400, {"__type": "ThrottlingException",
                                              "message": "Rate exceeded"})
        if action == DENIED:
            return self._reply(request, 400, {
                "__type": "AccessDeniedException",
                "message": f"User: arn:aws:iam::{ACCOUNT}:user/driver is not authorized to "
                           f"perform: ecs:{operation} because no identity-based policy "
                           "allows the ecs:" + operation + " action"})
        if operation == "ListTasks":
            params = json.loads(body or b"{}")
            # "When you specify startedBy as the filter, it must be the only filter that you
            # use" (botocore data/ecs/2014-11-13/service-2.json, ListTasksRequest.startedBy);
            # moto filters by all of them.
            others = [k for k in LIST_TASKS_FILTERS if params.get(k)]
            if params.get("startedBy") and others:
                return self._reply(request, 400, {
                    "__type": "InvalidParameterException",
                    "message": "startedBy must be the only filter of ListTasks, not with "
                               + ", ".join(others)})
            # "The default status filter is RUNNING" (ListTasksRequest.desiredStatus); moto
            # lists every status when none is given.
            params.setdefault("desiredStatus", "RUNNING")
            body = json.dumps(params).encode()
        if operation == "RegisterTaskDefinition":
            params = json.loads(body or b"{}")
            # ECS reads a container's secrets with the task execution role, and refuses a
            # definition with secrets but none ("Pass Secrets Manager secrets through Amazon
            # ECS environment variables", https://docs.aws.amazon.com/AmazonECS/latest/developerguide/secrets-envvar-secrets-manager.html);
            # moto registers it
            if any(c.get("secrets") for c in params.get("containerDefinitions", [])) \
                    and not params.get("executionRoleArn"):
                return self._reply(request, 400, {
                    "__type": "ClientException",
                    "message": "When you are specifying container secrets, you must also "
                               "specify a value for 'executionRoleArn'."})
        if action == CAPACITY:
            count = json.loads(body).get("count", 1)
            return self._reply(request, 200, {"tasks": [], "failures": [
                {"arn": "arn:aws:ecs:us-east-1:123456789012:container-instance/fargate",
                 "reason": CAPACITY_REASON}] * count})
        if operation == "GetServiceQuota" and plan.quota is not None:
            return self._reply(request, 200, {"Quota": {
                "ServiceCode": "fargate", "QuotaCode": json.loads(body)["QuotaCode"],
                "Value": plan.quota}})
        status, headers, data = self._forward(request, method, body)
        if operation == "DescribeTasks" and status == 200:
            reply = json.loads(data)
            plan.bodies.setdefault("DescribeTasks reply", []).append(reply)
            for task in reply.get("tasks", []):
                if str(task.get("stoppedReason", "")).startswith(SPOT_REASON):
                    task["stopCode"] = "SpotInterruption"
                elif str(task.get("stoppedReason", "")).startswith(PULL_FAILURES):
                    task["stopCode"] = "TaskFailedToStart"
            data = json.dumps(reply).encode()
        self._send(request, status, headers, data)

    def _forward(self, request: BaseHTTPRequestHandler, method: str,
                 body: bytes) -> tuple[int, dict[str, str], bytes]:
        connection = http.client.HTTPConnection(self.upstream, timeout=60)
        try:
            headers = {k: v for k, v in request.headers.items()
                       if k.lower() not in ("connection", "content-length")}
            connection.request(method, request.path, body=body, headers=headers)
            reply = connection.getresponse()
            data = reply.read()
            kept = {k: v for k, v in reply.getheaders()
                    if k.lower() in ("content-type", "x-amzn-requestid", "x-amz-crc32")}
            return reply.status, kept, data
        finally:
            connection.close()

    def _reply(self, request: BaseHTTPRequestHandler, status: int, body: dict[str, Any]) -> None:
        self._send(request, status, {"Content-Type": "application/x-amz-json-1.1"},
                   json.dumps(body).encode())

    def _send(self, request: BaseHTTPRequestHandler, status: int, headers: dict[str, str],
              data: bytes) -> None:
        request.send_response(status)
        for key, value in headers.items():
            if key.lower() != "x-amz-crc32":
                request.send_header(key, value)
        request.send_header("Content-Length", str(len(data)))
        request.end_headers()
        request.wfile.write(data)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


# ----------------------------------------------------------------------------- config
def backend_options(moto: MotoAws, plane: DataPlane, endpoint: str,
                    **overrides: Any) -> dict[str, Any]:
    """The [backend.aws] table of a run against the emulator."""
    account = moto.account
    return {
        "region": REGION, "cluster": CLUSTER, "subnets": [account.subnet],
        "security_group": account.security_group, "image": IMAGE,
        "execution_role_arn": account.execution_role_arn,
        "task_role_arn": account.task_role_arn, "log_group": LOG_GROUP,
        "endpoint_url": endpoint, "address_dir": str(plane.address_dir),
        "poll_interval_s": 0.05, "api_backoff_s": 0.02, "assign_public_ip": False,
        "sizing": "round_up",
        **overrides,
    }


def toml_table(name: str, values: dict[str, Any]) -> str:
    lines = [f"[{name}]"]
    for key, value in values.items():
        lines.append(f"{key} = {json.dumps(value)}")
    return "\n".join(lines) + "\n"


def make_backend(tmp_path: Path, options: dict[str, Any], run_id: str = "contract"
                 ) -> AwsBackend:
    return AwsBackend(BackendContext(runs_root=tmp_path / "runs", options=options,
                                     run_id=run_id))


@contextlib.contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
