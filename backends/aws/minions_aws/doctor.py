"""`minions doctor --backend aws`: can a run start here, and if not, what to fix.

Each check makes one or two read-only calls and turns its failure into the
step of infra/aws/README.md that fixes it.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import TYPE_CHECKING

from minions.backend import Check
from minions_aws.api import BotoCoreError, ClientError, error_code

if TYPE_CHECKING:
    from minions_aws.backend import AwsBackend

STACK = "deploy infra/aws/minions.yaml (infra/aws/README.md, step 2) and copy its outputs " \
        "into [backend.aws]"
_ECR_IMAGE = re.compile(r"^(?P<account>\d{12})\.dkr\.ecr\.(?P<region>[a-z0-9-]+)\.amazonaws\.com"
                        r"/(?P<repo>[^:@]+)(?::(?P<tag>[^@]+)|@(?P<digest>sha256:[0-9a-f]+))?$")


def _guard(name: str, fix: str, body: Callable[[], Check]) -> Check:
    try:
        return body()
    except (ClientError, BotoCoreError) as exc:
        return Check(name, False, f"{error_code(exc) or type(exc).__name__}: {exc}", fix)


def run_checks(backend: AwsBackend) -> list[Check]:
    options = backend.options
    api = backend.api
    checks = [Check("price sheet", True, backend.price_sheet().name)]
    for name, fix in options.missing_for_launch():
        checks.append(Check(f"option {name}", False, "is not set", f"set backend.aws.{name} "
                            f"(or MINIONS_AWS_{name.upper()}) to {fix}"))

    def credentials() -> Check:
        who = api.call("sts", "get_caller_identity")
        return Check("credentials", True, f"account {who['Account']} as {who['Arn']}")

    checks.append(_guard("credentials", "give boto3 credentials: `aws configure`, `aws sso "
                         "login` with AWS_PROFILE, or AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY",
                         credentials))
    if not checks[-1].ok:
        return checks          # every other check would fail the same way

    def cluster() -> Check:
        reply = api.call("ecs", "describe_clusters", clusters=[options.cluster])
        found = [c for c in reply.get("clusters", []) if c.get("status") == "ACTIVE"]
        if not found:
            return Check("cluster", False, f"{options.cluster!r} does not exist in "
                         f"{options.region}", STACK)
        providers = set(found[0].get("capacityProviders") or [])
        wanted = {"FARGATE", options.capacity}
        if options.learner == "gpu":
            wanted.add(options.gpu_capacity_provider)
        missing = sorted(wanted - providers)
        if missing:
            return Check("cluster", False, f"{options.cluster!r} lacks the capacity providers "
                         f"{', '.join(missing)}", STACK)
        return Check("cluster", True, f"{options.cluster!r} with {', '.join(sorted(providers))}")

    checks.append(_guard("cluster", STACK, cluster))

    def network() -> Check:
        subnets = api.call("ec2", "describe_subnets", SubnetIds=list(options.subnets))
        vpcs = {s["VpcId"] for s in subnets.get("Subnets", [])}
        groups = api.call("ec2", "describe_security_groups", GroupIds=[options.security_group])
        group = groups["SecurityGroups"][0]
        if group["VpcId"] not in vpcs:
            return Check("network", False, f"security group {options.security_group} is in "
                         f"{group['VpcId']}, the subnets in {', '.join(sorted(vpcs))}",
                         "use the stack's subnets and security group together")
        opens = [r for r in group.get("IpPermissions", [])
                 if r.get("IpProtocol") in ("tcp", "-1")
                 and r.get("FromPort", 0) <= options.port <= r.get("ToPort", 65535)]
        if not opens:
            return Check("network", False, f"security group {options.security_group} does not "
                         f"open port {options.port}",
                         "deploy the stack with DriverCidr set to your address (x.x.x.x/32)")
        cidrs = sorted({r.get("CidrIp", "") for p in opens for r in p.get("IpRanges", [])})
        return Check("network", True, f"{len(subnets['Subnets'])} subnets, port "
                     f"{options.port} open to {', '.join(cidrs) or 'other groups'}")

    if options.subnets and options.security_group:
        checks.append(_guard("network", "check backend.aws.subnets and security_group "
                             "against the stack outputs", network))

    def egress() -> Check:
        # Without a public IP a Fargate task reaches ECR, S3 (image layers) and CloudWatch
        # Logs only through a NAT gateway or VPC endpoints:
        # https://docs.aws.amazon.com/AmazonECR/latest/userguide/vpc-endpoints.html
        # (ecr.api, ecr.dkr, the S3 gateway and logs). EC2 DescribeRouteTables and
        # DescribeVpcEndpoints (botocore data/ec2/2016-11-15/service-2.json).
        subnets = api.call("ec2", "describe_subnets", SubnetIds=list(options.subnets))
        vpc_of = {s["SubnetId"]: s["VpcId"] for s in subnets.get("Subnets", [])}
        no_nat = []
        for subnet, vpc in sorted(vpc_of.items()):
            tables = api.call("ec2", "describe_route_tables", Filters=[
                {"Name": "association.subnet-id", "Values": [subnet]}]).get("RouteTables")
            if not tables:      # a subnet with no table of its own uses the VPC's main one
                tables = api.call("ec2", "describe_route_tables", Filters=[
                    {"Name": "vpc-id", "Values": [vpc]},
                    {"Name": "association.main", "Values": ["true"]}]).get("RouteTables")
            routes = [r for t in tables or [] for r in t.get("Routes", [])]
            if not any(r.get("NatGatewayId") and r.get("DestinationCidrBlock") == "0.0.0.0/0"
                       for r in routes):
                no_nat.append(subnet)
        if not no_nat:
            return Check("private egress", True, "no public IPs; every subnet routes "
                         "0.0.0.0/0 through a NAT gateway")
        region = options.region
        wanted = {f"com.amazonaws.{region}.ecr.api", f"com.amazonaws.{region}.ecr.dkr",
                  f"com.amazonaws.{region}.s3"}
        if options.log_group:
            wanted.add(f"com.amazonaws.{region}.logs")
        missing: set[str] = set()
        for vpc in sorted({vpc_of[s] for s in no_nat}):
            found = api.call("ec2", "describe_vpc_endpoints", Filters=[
                {"Name": "vpc-id", "Values": [vpc]},
                {"Name": "service-name", "Values": sorted(wanted)}]).get("VpcEndpoints", [])
            have = {e.get("ServiceName") for e in found
                    if str(e.get("State", "available")).lower() == "available"}
            missing |= wanted - have
        if missing:
            names = sorted(m.removeprefix(f"com.amazonaws.{region}.") for m in missing)
            return Check("private egress", False, "assign_public_ip = false, and the subnets "
                         f"{', '.join(no_nat)} have no NAT route and no VPC endpoints for "
                         f"{', '.join(names)}: "
                         "tasks there cannot pull their image",
                         "deploy infra/aws/minions.yaml with PrivateSubnets=nat or "
                         "PrivateSubnets=endpoints and use its PrivateSubnets output, or set "
                         "backend.aws.assign_public_ip = true with the public Subnets")
        return Check("private egress", True, "no public IPs; the VPC has endpoints for "
                     + ", ".join(sorted(wanted)))

    if options.subnets and not options.assign_public_ip:
        checks.append(_guard("private egress", "allow ec2:DescribeRouteTables and "
                             "ec2:DescribeVpcEndpoints, or check the subnets' routes by hand",
                             egress))

    def role(name: str, arn: str) -> Callable[[], Check]:
        def body() -> Check:
            found = api.call("iam", "get_role", RoleName=arn.rsplit("/", 1)[-1])
            trust = str(found["Role"].get("AssumeRolePolicyDocument", ""))
            if "ecs-tasks.amazonaws.com" not in trust:
                return Check(name, False, f"{arn} cannot be assumed by ECS tasks",
                             "trust ecs-tasks.amazonaws.com in its trust policy (the stack does)")
            return Check(name, True, arn)
        return body

    for name, arn in (("execution role", options.execution_role_arn),
                      ("task role", options.task_role_arn)):
        if arn:
            checks.append(_guard(name, f"use the stack output for the {name}", role(name, arn)))

    def quota() -> Check:
        value, source = backend.vcpu_quota()
        return Check("vCPU quota", True, f"{value:g} Fargate vCPUs at once ({source})")

    checks.append(_guard("vCPU quota", "allow servicequotas:GetServiceQuota, or set "
                         "backend.aws.vcpu_quota", quota))

    def image() -> Check:
        match = _ECR_IMAGE.match(options.image)
        if not match:
            return Check("image", True, f"{options.image} (not in ECR: ECS pulls it at launch, "
                         "not checked here)")
        image_id = {"imageDigest": match["digest"]} if match["digest"] else \
            {"imageTag": match["tag"] or "latest"}
        api.call("ecr", "describe_images", repositoryName=match["repo"], imageIds=[image_id])
        return Check("image", True, f"{options.image} is in ECR")

    if options.image:
        checks.append(_guard("image", "build and push the image: infra/aws/README.md, step 3",
                             image))

    def logs() -> Check:
        reply = api.call("logs", "describe_log_groups", logGroupNamePrefix=options.log_group)
        if not any(g.get("logGroupName") == options.log_group
                   for g in reply.get("logGroups", [])):
            return Check("log group", False, f"{options.log_group} does not exist", STACK)
        return Check("log group", True, options.log_group)

    if options.log_group:
        checks.append(_guard("log group", STACK, logs))
    return checks
