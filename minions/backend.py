"""The backend interface (v2): a backend places containers; the core does the rest.

A backend starts and stops instances of the function runtime
(`python -m minions.runtime`) and says where they listen. It knows nothing
about RL, the runtime's protocol or its settings; the core knows nothing
about clouds. A backend is a class in its own distribution, registered in
the `minions.backends` entry-point group:

    [project.entry-points."minions.backends"]
    local = "minions_local.backend:LocalBackend"

The core builds everything a function needs (`LaunchSpec.environment`,
the whole MINIONS_* set from `RuntimeSettings.to_env`, and
`LaunchSpec.secrets`), waits for readiness (address, then the gRPC health
check with the run's token and TLS: `minions.placement`), applies
deadlines, counts interruptions and applies price overrides. A backend
implements four verbs over plain dataclasses:

- `place(specs) -> list[Handle]`: start one instance per spec and return at
  once, without waiting. Pass `spec.environment` and `spec.secrets` to the
  runtime unchanged, adding only what the platform decides: where it
  listens and its name (`platform_environment(host, port, name)`). If some start and others
  fail, stop the started ones and raise LaunchError: a partial placement
  leaves nothing behind.
- `observe(handles) -> list[Observation]`: the platform's view of each
  instance now, in one batched query where the platform allows it: its
  state, its address once known, why it stopped, whether the platform
  interrupted it (Spot). Never raises for an instance that is gone
  (STOPPED, with the reason if known).
- `stop(handles)`: stop and delete; idempotent, never raises for an
  instance that is already gone.
- `find(run_id | None) -> list[Handle]`: every live instance of a run (or of
  every run of this backend when None), from the platform itself (tags,
  records), so `minions gc` and a resumed driver work after a crash.

and describes the platform: `price_sheet()` (and `price_sheet_for(role)`
when a role is billed elsewhere), `billed_resources(resources)`,
`max_instances(resources)` and `doctor()`.

A `Handle` carries the contract fields the core reads (instance id, run,
role, resources, request and expiry times) and the backend's private data
(a pid, an ARN, an execution name) in `private`, opaque to the core and
JSON-serialisable, as SkyPilot's ResourceHandle is.

Lifecycle: the core constructs a backend with a `BackendContext` for each
command (`deploy`, `gc`, `doctor`; `deploy` first calls `find(None)` to
remove what earlier runs left past their expiry), calls its verbs from
several threads at once (a backend guards its own shared state), and calls
`close()` once at the end, after stopping what the run placed. A backend
whose functions listen on addresses others can reach sets
`serves_public = True`: the core then makes a per-run certificate, sends its
key in the secrets (MINIONS_TLS_CERT / MINIONS_TLS_KEY) and pins it, so
every call is TLS to that certificate only.

Billing runs from `Handle.requested_at` (the placement request, image pull
included) to the stop; the core's ledger does the arithmetic with the
backend's PriceSheet. Secrets go to the platform's secure settings only and
are never logged. docs/backends.md has a whole backend in ~150 lines.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar

ROLES = ("actor", "learner")


class InstanceState(StrEnum):
    PENDING = "pending"   # requested, not yet running
    RUNNING = "running"   # the platform runs it (the core then health-checks its address)
    STOPPED = "stopped"   # gone (stopped, exited, or deleted)
    FAILED = "failed"     # the platform gave up on it


@dataclass(frozen=True)
class Resources:
    vcpus: float
    memory_gb: float
    gpus: int = 0
    gpu_type: str | None = None


@dataclass(frozen=True)
class LaunchSpec:
    """Everything a backend needs to place one runtime instance."""

    run_id: str
    role: str
    resources: Resources
    environment: Mapping[str, str]
    """The runtime's whole plain configuration (MINIONS_ROLE, MINIONS_RUN_ID, limits,
    threads, ...), built by the core: pass it unchanged, plus `platform_environment`."""
    secrets: Mapping[str, str]
    """Secret settings (MINIONS_TOKEN, MINIONS_TLS_KEY): the platform's secure variables
    or secret store only, never logged, never in a plain field anyone can describe."""
    expires_at: float
    """Epoch seconds after which the instance must be gone (a tag for gc sweeps)."""
    image: str | None = None
    """Container image (cloud backends); the local backend runs this Python."""


def platform_environment(host: str, port: int, instance_id: str = "",
                         port_fd: int | None = None, secrets_fd: int | None = None
                         ) -> dict[str, str]:
    """The only runtime settings a backend adds, those its platform decides: where the
    runtime listens (port 0: any free one), the name it gave the instance, and, for a
    backend that spawns the process itself, the pipes it talks to it over: the runtime
    writes the port it bound to `port_fd` and reads its secrets (one JSON object) from
    `secrets_fd`, so they never sit in its environment block."""
    env = {"MINIONS_HOST": host, "MINIONS_PORT": str(port)}
    if instance_id:
        env["MINIONS_INSTANCE_ID"] = instance_id
    if port_fd is not None:
        env["MINIONS_PORT_FD"] = str(port_fd)
    if secrets_fd is not None:
        env["MINIONS_SECRETS_FD"] = str(secrets_fd)
    return env


@dataclass(frozen=True)
class Handle:
    """One placed instance, as its backend placed it.

    The core reads the contract fields and never looks into `private`, which
    holds what the backend needs to observe, stop and find it again (a pid, an
    ARN, a container group name). Everything is JSON-serialisable
    (`to_record` / `from_record`), so a resumed driver or `minions gc` can stop
    what an earlier process placed.
    """

    instance_id: str
    run_id: str
    role: str
    resources: Resources
    requested_at: float
    """Epoch seconds of the placement request: billing starts here."""
    expires_at: float | None = None
    """Epoch seconds after which it must be gone; None when the platform did not say."""
    private: Mapping[str, Any] = field(default_factory=dict)

    def to_record(self) -> dict[str, Any]:
        return asdict(self) | {"private": dict(self.private)}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> Handle:
        res = record["resources"]
        return cls(str(record["instance_id"]), str(record["run_id"]), str(record["role"]),
                   Resources(float(res["vcpus"]), float(res["memory_gb"]),
                             int(res.get("gpus", 0)), res.get("gpu_type")),
                   float(record["requested_at"]),
                   None if record.get("expires_at") is None else float(record["expires_at"]),
                   dict(record.get("private") or {}))


@dataclass(frozen=True)
class Observation:
    """What the platform says about one instance now (`Backend.observe`)."""

    state: InstanceState
    address: str | None = None
    """host:port the runtime listens on, once the platform knows it."""
    reason: str = ""
    """Why it stopped or failed (the platform's reason, the tail of its log), or what
    a pending one waits for (pulling its image): the core quotes it on a timeout."""
    interrupted: bool = False
    """The platform reclaimed it (a Spot interruption), not the run."""


@dataclass(frozen=True)
class BackendContext:
    """What the core hands a backend when it builds one."""

    runs_root: Path
    options: Mapping[str, Any] = field(default_factory=dict)
    """The `[backend.<name>]` table of the config file, less what the core reads
    itself (`prices`)."""
    run_id: str | None = None
    run_dir: Path | None = None


@dataclass(frozen=True)
class PriceSheet:
    """Prices per resource-second and the billing rules of one platform."""

    name: str
    vcpu_second: float
    gb_second: float
    gpu_second: float = 0.0
    granularity_s: float = 1.0
    """Billed time is rounded up to a multiple of this."""
    minimum_s: float = 0.0
    """Every instance is billed at least this long."""
    currency: str = "USD"
    as_of: str = ""
    source: str = ""

    def billed_seconds(self, seconds: float) -> float:
        seconds = max(0.0, seconds)
        rounded = math.ceil(seconds / self.granularity_s - 1e-9) * self.granularity_s
        return max(self.minimum_s, rounded)

    def rate(self, resources: Resources) -> float:
        """Price of one second of `resources`."""
        return (resources.vcpus * self.vcpu_second + resources.memory_gb * self.gb_second
                + resources.gpus * self.gpu_second)

    def cost(self, resources: Resources, seconds: float) -> float:
        return self.rate(resources) * self.billed_seconds(seconds)


@dataclass(frozen=True)
class Check:
    """One finding of `Backend.doctor`."""

    name: str
    ok: bool
    detail: str
    fix: str = ""
    """What the user should do when the check fails."""


class Backend(ABC):
    """Base class of every backend plugin; see the module docstring."""

    name: ClassVar[str]
    serves_public: ClassVar[bool] = False
    """True when functions listen on reachable addresses: the core then requires TLS."""
    observe_interval_s: float = 1.0
    """How often the core may call `observe` while it waits for an instance (a cloud's
    API rate limits; the local backend answers from its own processes, at 10 ms)."""

    def __init__(self, context: BackendContext) -> None:
        self.context = context

    @abstractmethod
    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]: ...

    @abstractmethod
    def observe(self, handles: Sequence[Handle]) -> list[Observation]: ...

    @abstractmethod
    def stop(self, handles: Sequence[Handle]) -> None: ...

    @abstractmethod
    def find(self, run_id: str | None = None) -> list[Handle]: ...

    @abstractmethod
    def price_sheet(self) -> PriceSheet: ...

    def price_sheet_for(self, role: str) -> PriceSheet:
        """The sheet that bills instances of `role`, when a role runs on another
        service or capacity than the rest (Spot actors, a GPU learner elsewhere)."""
        return self.price_sheet()

    def billed_resources(self, resources: Resources) -> Resources:
        """What an instance asked for with `resources` is billed as (a platform that
        rounds sizes up, like Fargate, says so here); the budget check uses it."""
        return resources

    def max_instances(self, resources: Resources) -> int | None:
        """How many instances of `resources` the platform's quotas allow at once."""
        return None

    def doctor(self) -> list[Check]:
        """Check that a run can start here; override with the platform's checks."""
        return [Check("price sheet", True, self.price_sheet().name)]

    def close(self) -> None:  # noqa: B027 (optional hook; most backends hold nothing)
        """Release clients and connections (not instances)."""
