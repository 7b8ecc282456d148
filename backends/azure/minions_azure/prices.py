"""Dated price sheets of the Azure services the backend runs functions on.

The prices were recorded by hand from Azure's public pricing pages (they are
not fetched at run time, and they change): Linux, pay-as-you-go, East US, in
USD. Check the pages for your region and override them in the run's config
file: `[backend.azure.prices]` (`vcpu_hour`, `gb_hour`, `gpu_hour`, USD per
hour), or `[backend.azure.prices.learner]` for the GPU learner alone; the core
applies them (minions/backend_tables.py).

Both services bill per second from the start of the image pull until the
container stops; neither has a minimum duration.
"""

from __future__ import annotations

from minions import price_sheets
from minions.backend import PriceSheet
from minions_azure.config import AzureOptions

ACA_SOURCE = "https://azure.microsoft.com/en-us/pricing/details/container-apps/"

# ACI Linux, East US: $0.0405 per vCPU-hour, $0.00445 per GB-hour (recorded 2024-06); the
# local backend prices its subprocesses by the same sheet.
ACI_LINUX_EAST_US = price_sheets.ACI_LINUX_EAST_US

# ACA consumption plan, active usage: $0.000024 per vCPU-second and $0.000003
# per GiB-second (recorded 2024-11). Serverless GPU seconds, recorded by hand
# and approximate (the page lists them per region): T4 $0.000290, A100
# $0.001900 per GPU-second. Confirm them before trusting a GPU bill.
ACA_GPU_SECOND = {"T4": 0.000290, "A100": 0.001900}
ACA_VCPU_SECOND, ACA_GIB_SECOND = 0.000024, 0.000003
GIB_PER_GB = 1e9 / 2**30


def aca_gpu_sheet(options: AzureOptions) -> PriceSheet:
    """The GPU learner's sheet: Container Apps vCPU, memory and serverless GPU seconds."""
    return PriceSheet(
        name=f"Azure Container Apps ({options.gpu_type} serverless GPU, consumption)",
        vcpu_second=ACA_VCPU_SECOND, gb_second=ACA_GIB_SECOND * GIB_PER_GB,
        gpu_second=ACA_GPU_SECOND[options.gpu_type],
        granularity_s=1.0, minimum_s=0.0, as_of="2024-11", source=ACA_SOURCE,
    )


def price_sheet() -> PriceSheet:
    """The ACI sheet: actors, and a CPU learner."""
    return ACI_LINUX_EAST_US
