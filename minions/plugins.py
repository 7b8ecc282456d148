"""Plugin discovery through entry points: backends and schedulers.

A plugin is loaded lazily by name and checked against its interface when it
loads, not at first use. A name without an installed plugin gives an error
that says exactly what to install.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from minions.errors import PluginNotFoundError

BACKENDS = "minions.backends"
SCHEDULERS = "minions.schedulers"

INSTALL_HINTS = {
    (BACKENDS, name): f"pip install minions-{name} (or `pip install -e backends/{name}` "
                      "from a source checkout)"
    for name in ("local", "azure", "aws")
}
"""What to install for a backend the project ships: its distribution on PyPI."""


@dataclass(frozen=True)
class PluginInfo:
    group: str
    name: str
    target: str
    distribution: str
    version: str


def _entry_points(group: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=group)}


def installed(group: str) -> list[PluginInfo]:
    out = []
    for name, ep in sorted(_entry_points(group).items()):
        dist = ep.dist
        out.append(PluginInfo(group, name, ep.value, dist.name if dist else "?",
                              dist.version if dist else "?"))
    return out


def load(group: str, name: str, base: type) -> Any:
    """Load plugin `name` of `group` and check it is a concrete subclass of `base`."""
    eps = _entry_points(group)
    if name not in eps:
        kind = "backend" if group == BACKENDS else "scheduler"
        hint = INSTALL_HINTS.get((group, name))
        have = ", ".join(sorted(eps)) or "none"
        fix = f"install it: {hint}" if hint else (
            f"install a package that registers {name!r} in the {group!r} entry-point group")
        raise PluginNotFoundError(
            f"no {kind} named {name!r} is installed (installed: {have}); {fix}")
    try:
        plugin = eps[name].load()
    except ImportError as exc:
        raise PluginNotFoundError(
            f"plugin {name!r} ({eps[name].value}) failed to import: {exc}; "
            "reinstall its distribution with its dependencies") from exc
    if not (inspect.isclass(plugin) and issubclass(plugin, base)):
        raise PluginNotFoundError(f"plugin {name!r} ({eps[name].value}) is not a {base.__name__}")
    abstract = sorted(getattr(plugin, "__abstractmethods__", ()))
    if abstract:
        raise PluginNotFoundError(
            f"plugin {name!r} ({eps[name].value}) does not implement {', '.join(abstract)}")
    return plugin
