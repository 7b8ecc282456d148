"""minions: on-policy PPO on serverless containers.

The package imports nothing heavy: `deploy`, `resume`, `load_policy`,
`evaluate` and `Policy` load their modules (and torch) when first used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_LAZY = {"deploy": "minions.api", "resume": "minions.api", "load_policy": "minions.inference",
         "Policy": "minions.inference", "evaluate": "minions.evaluation"}

if TYPE_CHECKING:
    from minions.api import deploy, resume
    from minions.evaluation import evaluate
    from minions.inference import Policy, load_policy

__all__ = ["Policy", "__version__", "deploy", "evaluate", "load_policy", "resume"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'minions' has no attribute {name!r}")
