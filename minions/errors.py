"""The project's small error hierarchy.

Every error says what went wrong and, where there is one, what to do about
it; the CLI prints `str(error)` and exits non-zero, without a traceback.
"""

from __future__ import annotations


class MinionsError(Exception):
    """Base of every error minions raises on purpose."""


class ConfigError(MinionsError):
    """A configuration value is invalid; names the field and the fix."""

    def __init__(self, field: str, problem: str, fix: str = "") -> None:
        self.field = field
        self.problem = problem
        self.fix = fix
        message = f"config field `{field}`: {problem}"
        super().__init__(message + (f" ({fix})" if fix else ""))


class PluginNotFoundError(MinionsError):
    """A backend or scheduler name has no installed plugin."""


class BackendError(MinionsError):
    """A backend could not do what was asked (launch, query, terminate)."""


class LaunchError(BackendError):
    """An instance did not start or did not become ready in time."""


class PoolClosedError(MinionsError):
    """A launch was asked of a warm pool that is closing: the run is ending, so
    nothing may start that its final cleanup would not stop. Never retried."""


class FunctionError(MinionsError):
    """A call to a running function failed (crashed, refused, timed out)."""

    def __init__(self, instance_id: str, method: str, detail: str) -> None:
        self.instance_id = instance_id
        self.method = method
        super().__init__(f"{method} on instance {instance_id} failed: {detail}")


class WireError(MinionsError):
    """A message on the wire is malformed or over its limits."""


class RunDirectoryError(MinionsError):
    """The run directory cannot be written (full disk, permissions) or holds another run."""


class RecoveryError(MinionsError):
    """A run directory cannot be resumed (missing, incompatible, or corrupt)."""


class TraceError(MinionsError):
    """A folder of recorded runs (the scheduler simulator's data) is missing or unusable."""


class WorkloadError(MinionsError):
    """The environment or policy cannot be built (unknown id, unsupported space)."""


class NonFiniteError(MinionsError):
    """A function answered with NaN or infinite numbers (policy weights, a rollout).

    Never retried: the run stops before using them, so its last checkpoint
    holds the last good state.
    """

    def __init__(self, instance_id: str, method: str, what: str) -> None:
        self.instance_id = instance_id
        self.method = method
        super().__init__(
            f"{method} on instance {instance_id} answered with {what} holding NaN or inf; "
            "the run stopped without using it, and its last checkpoint (checkpoint.pt in the "
            "run folder) still holds the last good state. Continue from it with `minions "
            "deploy --resume <run folder>`; if it happens again, training diverged there: "
            "start a new run with a lower learning_rate (or max_grad_norm)")
