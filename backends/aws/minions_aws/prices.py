"""Dated price sheets of AWS Fargate (and of the GPU learner's EC2 capacity).

Prices are recorded by hand from the public pricing pages (never fetched
at run time), for US East (N. Virginia), Linux. Fargate bills per second
with a one-minute minimum, from the start of the image pull until the
task stops; the sheets carry that rule (`minimum_s=60`), and the core's
ledger applies it to every task.

Fargate Spot prices float with supply and demand (AWS moves them slowly,
typically 50-70% below on-demand); the recorded value is one observation.
Fargate Spot runs x86_64 tasks only, so there is no ARM Spot sheet.

Override any rate with `[backend.aws.prices]` (USD per hour: vcpu_hour, gb_hour,
gpu_hour; per role in `[backend.aws.prices.actor]`), which the core applies.
"""

from __future__ import annotations

from minions.backend import PriceSheet

FARGATE_PRICING_URL = "https://aws.amazon.com/fargate/pricing/"
EC2_PRICING_URL = "https://aws.amazon.com/ec2/pricing/on-demand/"
AS_OF = "2025-06"
HOUR = 3600.0
BILLING_MINIMUM_S = 60.0

# (per vCPU-hour, per GB-hour), us-east-1, Linux
ON_DEMAND_X86 = (0.04048, 0.004445)
ON_DEMAND_ARM = (0.03238, 0.00356)
SPOT_X86 = (0.01334053, 0.00146489)

# The GPU learner runs on a g4dn.xlarge (4 vCPU, 16 GiB, one NVIDIA T4),
# $0.526 an hour on demand. The ledger bills a task's vCPUs and GB at the
# Fargate rates, so the per-GPU rate is what is left of the instance price
# after a 4 vCPU / 16 GB task's share: 0.526 - (4 x 0.04048 + 16 x 0.004445).
G4DN_XLARGE_HOUR = 0.526
GPU_HOUR = G4DN_XLARGE_HOUR - (4 * ON_DEMAND_X86[0] + 16 * ON_DEMAND_X86[1])


def fargate_sheet(architecture: str = "X86_64", spot: bool = False,
                  gpu_hour: float = GPU_HOUR) -> PriceSheet:
    """The Fargate sheet of one architecture and capacity, per second, 1-minute minimum."""
    if spot and architecture != "X86_64":
        raise ValueError("Fargate Spot runs x86_64 tasks only")
    vcpu_hour, gb_hour = SPOT_X86 if spot else (
        ON_DEMAND_ARM if architecture == "ARM64" else ON_DEMAND_X86)
    kind = "Spot" if spot else "on-demand"
    arch = "ARM" if architecture == "ARM64" else "x86"
    return PriceSheet(
        name=f"AWS Fargate (Linux/{arch}, {kind}, us-east-1)",
        vcpu_second=vcpu_hour / HOUR, gb_second=gb_hour / HOUR, gpu_second=gpu_hour / HOUR,
        granularity_s=1.0, minimum_s=BILLING_MINIMUM_S, as_of=AS_OF,
        source=f"{FARGATE_PRICING_URL} (recorded by hand; GPU: g4dn.xlarge, {EC2_PRICING_URL})",
    )
