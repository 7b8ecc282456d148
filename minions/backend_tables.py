"""The tables of a `[backend.NAME]` section that the core reads, for every backend.

- `[backend.NAME.prices]`: override the backend's price sheet, in USD per hour
  (`vcpu_hour`, `gb_hour`, `gpu_hour`), for every role, or for one role in
  `[backend.NAME.prices.actor]` / `[backend.NAME.prices.learner]`.
- `[backend.NAME.faults]`: fault injection for tests and benches, the keys of
  `minions/runtime/faults.py` plus `instances` (give the plan to only the
  first N instances of the roles it names; 0: all), so a test can make
  exactly one straggler. The core passes it to the runtime as MINIONS_FAULTS.

The backend gets the rest of its section; it never sees these two.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from minions.backend import Backend, BackendContext, PriceSheet
from minions.config import plugin_options
from minions.errors import ConfigError
from minions.runtime.faults import KNOWN as FAULT_KEYS

CORE_TABLES = ("prices", "faults")
HOUR_S = 3600.0


@dataclass(frozen=True)
class PriceOverride:
    """USD per hour of each resource; None keeps the backend's price."""

    vcpu_hour: float | None = None
    gb_hour: float | None = None
    gpu_hour: float | None = None

    def check(self, section: str) -> PriceOverride:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None and value < 0:
                raise ConfigError(f"{section}.{f.name}", f"{value!r} must be a price >= 0")
        return self

    def apply(self, sheet: PriceSheet, section: str) -> PriceSheet:
        if self == PriceOverride():
            return sheet

        def per_second(hourly: float | None, base: float) -> float:
            return base if hourly is None else hourly / HOUR_S

        return dataclasses.replace(
            sheet, name=f"{sheet.name}, prices from [{section}]",
            vcpu_second=per_second(self.vcpu_hour, sheet.vcpu_second),
            gb_second=per_second(self.gb_hour, sheet.gb_second),
            gpu_second=per_second(self.gpu_hour, sheet.gpu_second),
            as_of="config", source=f"[{section}] in the run's config file")


@dataclass(frozen=True)
class Prices:
    """The overrides of every role, and of one role over those."""

    section: str
    common: PriceOverride = PriceOverride()
    by_role: Mapping[str, PriceOverride] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_table(cls, section: str, table: Mapping[str, Any]) -> Prices:
        if not isinstance(table, Mapping):
            raise ConfigError(section, "must be a table of prices per hour")
        roles = {k: v for k, v in table.items() if k in ("actor", "learner")}
        common = {k: v for k, v in table.items() if k not in roles}
        return cls(section, plugin_options(PriceOverride, section, common).check(section),
                   {role: plugin_options(PriceOverride, f"{section}.{role}", t)
                    .check(f"{section}.{role}") for role, t in roles.items()})

    def apply(self, sheet: PriceSheet, role: str) -> PriceSheet:
        sheet = self.common.apply(sheet, self.section)
        own = self.by_role.get(role)
        return own.apply(sheet, f"{self.section}.{role}") if own else sheet


class FaultInjection:
    """Hands the fault plan to the instances it applies to, counting them (thread-safe)."""

    def __init__(self, section: str, table: Mapping[str, Any]) -> None:
        if not isinstance(table, Mapping):
            raise ConfigError(section, "must be a table (see minions/runtime/faults.py)")
        plan = dict(table)
        instances = plan.pop("instances", 0)
        unknown = sorted(set(plan) - FAULT_KEYS)
        if unknown:
            raise ConfigError(f"{section}.{unknown[0]}", "is not a fault key",
                              f"known: {', '.join(sorted(FAULT_KEYS | {'instances'}))}")
        if not isinstance(instances, int) or instances < 0:
            raise ConfigError(f"{section}.instances", f"{instances!r} must be an integer >= 0")
        self.plan, self.instances = plan, instances
        self.roles = tuple(plan.get("roles", ("actor", "learner")))
        self._given = 0
        self._lock = threading.Lock()

    def for_instance(self, role: str) -> str | None:
        """MINIONS_FAULTS for the next instance of `role`, or None when it gets none."""
        if role not in self.roles:
            return None
        with self._lock:
            if self.instances and self._given >= self.instances:
                return None
            self._given += 1
        return json.dumps(self.plan)


@dataclass(frozen=True)
class BackendSection:
    """A `[backend.NAME]` section split into what the core reads and the backend's own."""

    options: Mapping[str, Any]
    prices: Prices
    faults: FaultInjection | None

    @classmethod
    def split(cls, name: str, section: Mapping[str, Any]) -> BackendSection:
        own = {k: v for k, v in section.items() if k not in CORE_TABLES}
        prefix = f"backend.{name}"
        faults = section.get("faults")
        return cls(own, Prices.from_table(f"{prefix}.prices", section.get("prices", {})),
                   FaultInjection(f"{prefix}.faults", faults) if faults else None)


@dataclass
class OpenedBackend:
    """A backend built for one command, with the tables the core read from its section."""

    backend: Backend
    section: BackendSection

    def price_sheet(self, role: str) -> PriceSheet:
        """What instances of `role` are billed by: the backend's sheet, overridden."""
        return self.section.prices.apply(self.backend.price_sheet_for(role), role)


def open_backend(name: str, section: Mapping[str, Any], runs_root: Path,
                 run_id: str | None = None, run_dir: Path | None = None) -> OpenedBackend:
    """Load backend `name` (its plugin) and build it with its own part of `section`."""
    from minions import plugins

    split = BackendSection.split(name, section)
    cls = plugins.load(plugins.BACKENDS, name, Backend)
    return OpenedBackend(cls(BackendContext(runs_root, split.options, run_id, run_dir)), split)
