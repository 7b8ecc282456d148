"""The cost ledger: every instance's billed life, from launch request to stop.

Cost is computed from the backend's PriceSheet (rate, granularity, minimum)
over the instance's whole life, so warm-pool idle time is billed exactly as
a cloud would bill it. Each closed instance is appended to `ledger.jsonl`
as one line, with each call's start and end (the timeline of `minions
report`); `total()` is the sum of those lines plus what open instances
have cost so far. Each launch is also appended to `ledger-open.jsonl`, so
after a killed driver `recover` finds every instance that was never closed.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from minions import jsonl
from minions.backend import Handle, PriceSheet, Resources


@dataclass
class InstanceLife:
    instance_id: str
    role: str
    resources: Resources
    requested_at: float
    ready_at: float | None = None
    stopped_at: float | None = None
    busy_seconds: float = 0.0
    calls: int = 0
    billed_seconds: float = 0.0
    cost: float = 0.0
    busy: list[tuple[float, float]] = field(default_factory=list)
    """Each call's (start, end), wall-clock seconds like `requested_at`: what the
    report's instance timeline draws. A ledger line written before it was recorded
    has no `busy` key (its lives come back with none)."""

    @property
    def life_seconds(self) -> float:
        end = self.stopped_at if self.stopped_at is not None else time.time()
        return max(0.0, end - self.requested_at)

    @property
    def idle_seconds(self) -> float:
        """Life not spent in a call: cold start plus warm idle."""
        return max(0.0, self.life_seconds - self.busy_seconds)


@dataclass
class Ledger:
    prices: PriceSheet
    """The run's price sheet; a role in `role_prices` is billed by its own."""
    path: Path | None = None
    role_prices: dict[str, PriceSheet] = field(default_factory=dict)
    lives: dict[str, InstanceLife] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def open_path(self) -> Path | None:
        return None if self.path is None else self.path.with_name(self.path.stem + "-open.jsonl")

    def opened(self, instance: Handle) -> None:
        with self._lock:
            self.lives[instance.instance_id] = InstanceLife(
                instance.instance_id, instance.role, instance.resources, instance.requested_at)
            if self.open_path is not None:
                jsonl.append(self.open_path, {"instance_id": instance.instance_id,
                                         "role": instance.role,
                                         "resources": asdict(instance.resources),
                                         "requested_at": instance.requested_at})

    def recover(self, live_ids: set[str], max_life_s: float) -> list[str]:
        """Load a killed run's ledger files back; return the ids still open.

        Closed instances come back as billed. A launch that was never closed
        and is not in `live_ids` (it exited or was removed meanwhile) is
        closed now at the latest time it could have lived: its maximum
        lifetime, or now if sooner, so recovered spend is never understated.
        Ids in `live_ids` stay open for the caller to terminate and close.
        """
        if self.path is None:
            return []
        closed = read_ledger(self.path) if self.path.exists() else []
        launched = read_ledger(self.open_path) if self.open_path and self.open_path.exists() \
            else []
        with self._lock:
            for r in closed:
                life = InstanceLife(r["instance_id"], r["role"], Resources(**r["resources"]),
                                    float(r["requested_at"]))
                for name in ("ready_at", "stopped_at", "busy_seconds", "billed_seconds", "cost"):
                    setattr(life, name, r.get(name))
                life.calls = int(r.get("calls", 0))
                life.busy = [(float(start), float(end)) for start, end in r.get("busy", [])]
                self.lives[life.instance_id] = life
            unclosed = [r for r in launched if r["instance_id"] not in self.lives]
            for r in unclosed:
                self.lives[r["instance_id"]] = InstanceLife(
                    r["instance_id"], r["role"], Resources(**r["resources"]),
                    float(r["requested_at"]))
        still_open = []
        for r in unclosed:
            iid = str(r["instance_id"])
            if iid in live_ids:
                still_open.append(iid)
            else:
                latest = float(r["requested_at"]) + max_life_s
                self.closed(iid, at=min(time.time(), latest))
        return still_open

    def ready(self, instance_id: str, at: float | None = None) -> None:
        with self._lock:
            self.lives[instance_id].ready_at = at or time.time()

    def busy(self, instance_id: str, seconds: float) -> None:
        """Count a call of `seconds` that has just ended (its interval ends now)."""
        now = time.time()
        with self._lock:
            life = self.lives[instance_id]
            life.busy_seconds += seconds
            life.calls += 1
            life.busy.append((now - seconds, now))

    def closed(self, instance_id: str, at: float | None = None) -> InstanceLife:
        with self._lock:
            life = self.lives[instance_id]
            if life.stopped_at is not None:
                return life
            life.stopped_at = at or time.time()
            sheet = self.sheet(life.role)
            life.billed_seconds = sheet.billed_seconds(life.life_seconds)
            life.cost = sheet.rate(life.resources) * life.billed_seconds
            if self.path is not None:
                jsonl.append(self.path, asdict(life) | {
                    "idle_seconds": life.idle_seconds, "life_seconds": life.life_seconds,
                    # milliseconds: enough for a timeline, and a long life's line stays short
                    "busy": [[round(start, 3), round(end, 3)] for start, end in life.busy]})
            return life

    def cost_of(self, life: InstanceLife) -> float:
        if life.stopped_at is not None:
            return life.cost
        return self.sheet(life.role).cost(life.resources, life.life_seconds)

    def sheet(self, role: str) -> PriceSheet:
        """The price sheet that bills instances of `role`."""
        return self.role_prices.get(role, self.prices)

    def total(self) -> float:
        """Spend so far: closed instances as billed, open ones as billed if stopped now."""
        with self._lock:
            return sum(self.cost_of(life) for life in self.lives.values())

    def snapshot(self) -> list[InstanceLife]:
        """Every life, open or closed, as of now (the list is a copy; the lives are not)."""
        with self._lock:
            return list(self.lives.values())

    def open_lives(self) -> list[InstanceLife]:
        with self._lock:
            return [life for life in self.lives.values() if life.stopped_at is None]

    def summary(self) -> dict[str, float]:
        with self._lock:
            lives = list(self.lives.values())
        by_role: dict[str, float] = {}
        for life in lives:
            by_role[life.role] = by_role.get(life.role, 0.0) + self.cost_of(life)
        return {
            "instances": float(len(lives)),
            "cost": sum(by_role.values()),
            **{f"cost_{role}": cost for role, cost in sorted(by_role.items())},
            "busy_seconds": sum(life.busy_seconds for life in lives),
            "idle_seconds": sum(life.idle_seconds for life in lives),
        }


read_ledger = jsonl.read
"""The records of a ledger file (a torn last line skipped)."""
