"""The local backend's options (`[backend.local]`) and its price sheet."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from minions import price_sheets
from minions.config import plugin_options
from minions.errors import ConfigError

ACI_LINUX_EAST_US = price_sheets.ACI_LINUX_EAST_US
"""What a local run is priced at: what it would cost on ACI (override it in
[backend.local.prices], in USD per hour)."""


@dataclass(frozen=True)
class LocalOptions:
    python: str = sys.executable
    """Interpreter that runs `-m minions.runtime` (this one by default)."""
    host: str = "127.0.0.1"
    terminate_grace_s: float = 3.0
    """Seconds between SIGTERM and SIGKILL."""
    fork_server: bool = True
    """Fork each runtime from a template process that imported torch, gymnasium and
    gRPC once per run (`minions.runtime.forkserver`): a cold start of milliseconds,
    not a second of imports. False: spawn `python -P -m minions.runtime` per instance.
    A template that cannot start (or fork safely) falls back to spawning, with a warning."""

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any]) -> LocalOptions:
        options = plugin_options(cls, "backend.local", raw)
        if options.terminate_grace_s < 0:
            raise ConfigError("backend.local.terminate_grace_s", "must be >= 0")
        return options
