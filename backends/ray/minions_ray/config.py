"""The Ray backend's options (`[backend.ray]`) and its price sheet."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from minions import price_sheets
from minions.backend import PriceSheet
from minions.config import plugin_options
from minions.errors import ConfigError

HOUR_S = 3600.0
EMBEDDED_CPUS = 32.0
"""Logical CPUs of the embedded Ray when num_cpus is not set: a stand-in for a
cluster, it oversubscribes this machine as the local backend does (Ray's own default,
the core count, would leave a default run's 4 actors and learner pending on 2 cores)."""

DEFAULT_SHEET = dataclasses.replace(
    price_sheets.ACI_LINUX_EAST_US,
    name="Ray cluster, no price set in [backend.ray]: priced as Azure Container Instances "
         "(Linux, East US, pay-as-you-go)")
"""What a Ray run is priced at when the config names no prices: a cluster's cost is
the user's machines, which we cannot know, and a run priced at 0 would make every
budget infinite; so ACI's per-second rates stand in, and the sheet's name says so."""


@dataclass(frozen=True)
class RayOptions:
    address: str = ""
    """Empty: start an embedded local Ray on 127.0.0.1 and shut it down at the end;
    "auto" or "ray://head:10001": join that cluster."""
    namespace: str = "minions"
    """Ray namespace of the runtime actors (each is named RUN_ID/INSTANCE_ID in it)."""
    num_cpus: float = 0.0
    """Logical CPUs of the embedded Ray; 0: EMBEDDED_CPUS."""
    node_type: str = ""
    """Names the price sheet below (e.g. "m7i.2xlarge on-demand")."""
    vcpu_hour: float = 0.0
    gb_hour: float = 0.0
    gpu_hour: float = 0.0
    as_of: str = ""
    """When the prices above were read (required with them)."""
    source: str = ""

    @property
    def embedded(self) -> bool:
        return not self.address

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any],
                     env: Mapping[str, str] | None = None) -> RayOptions:
        options = plugin_options(cls, "backend.ray", raw,
                                  os.environ if env is None else env, "MINIONS_RAY_")
        if options.num_cpus < 0:
            raise ConfigError("backend.ray.num_cpus", "must be >= 0 (0: the default)")
        if not options.namespace:
            raise ConfigError("backend.ray.namespace", "must not be empty")
        for name in ("vcpu_hour", "gb_hour", "gpu_hour"):
            if getattr(options, name) < 0:
                raise ConfigError(f"backend.ray.{name}", "must be a price >= 0 (USD per hour)")
        priced = options.vcpu_hour or options.gb_hour or options.gpu_hour
        if priced and not options.vcpu_hour:
            raise ConfigError("backend.ray.vcpu_hour", "must be > 0 when prices are set",
                              "set the node type's price per vCPU-hour")
        if priced and not options.as_of:
            raise ConfigError("backend.ray.as_of", "is required with prices",
                              'say when they were read, e.g. as_of = "2026-01"')
        return options

    def price_sheet(self) -> PriceSheet:
        if not self.vcpu_hour:
            return DEFAULT_SHEET
        return PriceSheet(
            name=f"Ray cluster ({self.node_type or 'its nodes'}), prices from [backend.ray]",
            vcpu_second=self.vcpu_hour / HOUR_S, gb_second=self.gb_hour / HOUR_S,
            gpu_second=self.gpu_hour / HOUR_S, as_of=self.as_of,
            source=self.source or "[backend.ray] in the run's config file")
