"""The budget as a hard constraint: spend never exceeds the budget B.

Two mechanisms, one for planning and one for the guarantee:

1. The pre-round bound (`worst_case_round_cost`, `affordable_actors`). Before
   each round the trainer prices the most the round can add to the bill and
   lowers I_k (or stops, saying why) until it fits the budget left. A phase
   of role r (actor, learner) lasts at most

       P_r = (1 + retries) x (L_r + C_r)

   where L_r (launch to ready) and C_r (one call) are, once the run has
   measured them (`Observed`, from the ledger: ready_at - requested_at and
   each call's busy interval), min(timeout, factor x max observed + floor),
   and the launch and call timeouts before any measurement of that role.
   The round's horizon is H = P_actor + P_learner + terminate margin +
   watchdog slack (two ticks); every instance open now, and every instance
   the round may launch (its cold actors, one more per actor and retry, the
   learners), is billed as living H more, by the sheet's granularity and
   minimum, and never beyond the hard lifetime cap (launch timeout + the
   functions' own max_lifetime_s + terminate margin: the runtime's watchdog
   exits at max_lifetime_s whatever the driver does, and idle_limit_s
   sooner when no call comes, so that is the most any instance can bill even
   if the driver dies). With measured times a call may still run past its
   measured bound (up to its timeout): the bound only chooses I_k.

2. The guarantee is the budget watchdog (`BudgetWatchdog`), a driver thread
   that every tick (0.25 s) does the ledger's arithmetic, no backend call:
   spend so far (closed instances as billed, open ones as billed if stopped
   now) plus the cost of stopping everything open (each open instance living
   another terminate margin + two ticks, billed by its sheet), plus the
   launches being placed. When that reaches B it stops every instance of
   the run through the pool, cancels the calls in flight, refuses launches
   and the run ends with stop reason "budget" and a message with the
   numbers. Launches pass the same check first (`reserve`), so no launch can
   commit money (a minimum billing, say) that stopping could not get back.
   At the tick before it fired, the projection (which covers every open
   instance until one tick later plus the stop) was below B, so the final
   bill is too.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

from minions.backend import PriceSheet, Resources
from minions.billing import Ledger
from minions.errors import MinionsError

log = logging.getLogger("minions.budget")

TERMINATE_MARGIN_S = 10.0
"""The most stopping an instance takes (from the stop request to the end of its bill)."""
MEASURED_FACTOR = 2.0
"""A measured phase time is bounded by this times the longest observed, ..."""
MEASURED_FLOOR_S = 5.0
"""... plus this many seconds."""
WATCH_TICK_S = 0.25
"""How often the budget watchdog checks the ledger."""
ROLES = ("actor", "learner")


class BudgetStop(MinionsError):
    """The budget watchdog stopped the run: nothing more may be launched or retried."""


@dataclass(frozen=True)
class RoundLimits:
    """The limits the pre-round bound assumes: the configured timeouts, and per role
    the measured launch and call bounds that replace them (None: not measured)."""

    launch_timeout_s: float
    call_timeout_s: float
    call_retries: int
    terminate_margin_s: float = TERMINATE_MARGIN_S
    launch_s: Mapping[str, float] = field(default_factory=dict)
    """Measured launch-to-ready bound per role (factor x max + floor, capped)."""
    call_s: Mapping[str, float] = field(default_factory=dict)
    """Measured call-seconds bound per role."""
    slack_s: float = 0.0
    """The watchdog's reaction (two ticks): a round within H never makes it fire."""
    max_life_s: float | None = None
    """The hard cap on any instance's billed life (None: none)."""

    def launch(self, role: str) -> float:
        return min(self.launch_timeout_s, self.launch_s.get(role, self.launch_timeout_s))

    def call(self, role: str) -> float:
        return min(self.call_timeout_s, self.call_s.get(role, self.call_timeout_s))

    def phase(self, role: str) -> float:
        """Longest a phase of `role` can last (by the bound): every attempt launches and calls."""
        return (1 + self.call_retries) * (self.launch(role) + self.call(role))

    @property
    def phase_s(self) -> float:
        """The longer of the two phases."""
        return max(self.phase(role) for role in ROLES)

    @property
    def horizon_s(self) -> float:
        """Longest any instance open now or launched in the round can live past now."""
        return (self.phase("actor") + self.phase("learner") + self.terminate_margin_s
                + self.slack_s)

    def describe(self) -> str:
        """How the bound was computed, for messages."""
        parts = []
        for role in ROLES:
            launch = (f"launch {self.launch(role):.1f} s (measured)" if role in self.launch_s
                      else f"launch {self.launch(role):.0f} s (timeout)")
            call = (f"call {self.call(role):.1f} s (measured)" if role in self.call_s
                    else f"call {self.call(role):.0f} s (timeout)")
            parts.append(f"{role} {launch}, {call}")
        return (f"horizon {self.horizon_s:.0f} s = 2 phases of (1 + {self.call_retries} "
                f"retries) x (launch + call) + {self.terminate_margin_s:g} s stop + "
                f"{self.slack_s:g} s watchdog; " + "; ".join(parts))


@dataclass(frozen=True)
class Observed:
    """The longest launch-to-ready and call the run has measured, per role."""

    launch_s: dict[str, float] = field(default_factory=dict)
    call_s: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_ledger(cls, ledger: Ledger) -> Observed:
        launch: dict[str, float] = {}
        call: dict[str, float] = {}
        for life in ledger.snapshot():
            if life.ready_at is not None:
                launch[life.role] = max(launch.get(life.role, 0.0),
                                        life.ready_at - life.requested_at)
            for start, end in list(life.busy):
                call[life.role] = max(call.get(life.role, 0.0), end - start)
        return cls(launch, call)

    def limits(self, launch_timeout_s: float, call_timeout_s: float, call_retries: int,
               max_lifetime_s: float | None = None,
               terminate_margin_s: float | None = None, factor: float | None = None,
               floor_s: float | None = None, slack_s: float | None = None) -> RoundLimits:
        """The round's limits: measured times x factor + floor where there are any
        (defaults: this module's constants, read when called)."""
        terminate_margin_s = TERMINATE_MARGIN_S if terminate_margin_s is None \
            else terminate_margin_s
        factor = MEASURED_FACTOR if factor is None else factor
        floor_s = MEASURED_FLOOR_S if floor_s is None else floor_s
        slack_s = 2 * WATCH_TICK_S if slack_s is None else slack_s
        return RoundLimits(
            launch_timeout_s, call_timeout_s, call_retries, terminate_margin_s,
            {r: factor * s + floor_s for r, s in self.launch_s.items()},
            {r: factor * s + floor_s for r, s in self.call_s.items()}, slack_s,
            None if max_lifetime_s is None
            else launch_timeout_s + max_lifetime_s + terminate_margin_s)


@dataclass(frozen=True)
class OpenLife:
    """An instance billing now: its resources, how long it has lived so far, and its
    price sheet when it is not the round's actor sheet."""

    resources: Resources
    life_seconds: float
    prices: PriceSheet | None = None


def _capped(limits: RoundLimits, life: float) -> float:
    return life if limits.max_life_s is None else min(life, limits.max_life_s)


def worst_case_round_cost(prices: PriceSheet, open_lives: Sequence[OpenLife],
                          actor: Resources, learner: Resources, actors: int, warm_actors: int,
                          limits: RoundLimits, learner_prices: PriceSheet | None = None,
                          warm_learners: int = 0) -> float:
    """The most the next round can add to the bill, by `limits`.

    Each instance open now lives at most one horizon longer (billed by the
    sheet's granularity and minimum). The round launches at most its cold
    actors, one more actor per actor and retry, and 2 + retries learners (a
    failed pre-warm is followed by a launch on demand) or, with a learner
    warm (no pre-warm), one per retry; each lives at most one horizon, and
    no instance beyond the hard lifetime cap. `prices` bills actors,
    `learner_prices` (default: the same) the learner.
    """
    horizon = limits.horizon_s
    learner_prices = learner_prices or prices
    extra = 0.0
    for life in open_lives:
        sheet = life.prices or prices
        end = max(life.life_seconds, _capped(limits, life.life_seconds + horizon))
        extra += sheet.rate(life.resources) * (
            sheet.billed_seconds(end) - sheet.billed_seconds(life.life_seconds))
    new_actors = max(0, actors - warm_actors) + actors * limits.call_retries
    new_learners = limits.call_retries + (0 if warm_learners > 0 else 2)
    extra += new_actors * prices.cost(actor, _capped(limits, horizon))
    extra += new_learners * learner_prices.cost(learner, _capped(limits, horizon))
    return extra


def affordable_actors(wanted: int, budget_left: float, prices: PriceSheet,
                      open_lives: Sequence[OpenLife], actor: Resources, learner: Resources,
                      warm_actors: int, limits: RoundLimits,
                      learner_prices: PriceSheet | None = None,
                      warm_learners: int = 0) -> int:
    """The largest I_k <= wanted whose worst case fits `budget_left` (0: stop)."""
    return largest_affordable(wanted, budget_left, lambda actors: worst_case_round_cost(
        prices, open_lives, actor, learner, actors, warm_actors, limits, learner_prices,
        warm_learners))


def largest_affordable(wanted: int, budget_left: float, bound: Callable[[int], float]) -> int:
    """The largest I_k <= wanted whose round `bound(I_k)` fits `budget_left` (0: none)."""
    actors = wanted
    while actors >= 1 and bound(actors) > budget_left:
        actors -= 1
    return max(0, actors)


# ---------------------------------------------------------------- the watchdog
def projected_stop(ledger: Ledger, lookahead_s: float, now: float | None = None
                   ) -> tuple[float, float, int]:
    """(spend so far, the cost of stopping every open instance, how many are open).

    Stopping: each open instance lives `lookahead_s` more, billed by its sheet.
    Only the ledger's arithmetic: no backend call.
    """
    now = time.time() if now is None else now
    lives = ledger.snapshot()
    spend = stopping = 0.0
    opened = 0
    for life in lives:
        if life.stopped_at is not None:
            spend += life.cost
            continue
        opened += 1
        sheet = ledger.sheet(life.role)
        age = max(0.0, now - life.requested_at)
        rate = sheet.rate(life.resources)
        spend += rate * sheet.billed_seconds(age)
        stopping += rate * (sheet.billed_seconds(age + lookahead_s) - sheet.billed_seconds(age))
    return spend, stopping, opened


class BudgetWatchdog:
    """Stops the whole run before its spend plus the cost of stopping reaches the budget.

    `halt` stops every instance of the run (cancelling its calls) and returns
    how many it stopped; `resources` are the billed sizes per role (for the
    launches `reserve` checks). `round` is set by the trainer for the message.
    """

    def __init__(self, ledger: Ledger, budget: float, halt: Callable[[], int],
                 resources: Mapping[str, Resources],
                 terminate_margin_s: float | None = None,
                 tick_s: float | None = None) -> None:
        self.ledger, self.budget, self.halt = ledger, budget, halt
        self.resources = dict(resources)
        self.tick_s = WATCH_TICK_S if tick_s is None else tick_s
        margin = TERMINATE_MARGIN_S if terminate_margin_s is None else terminate_margin_s
        self.lookahead_s = margin + 2 * self.tick_s
        self.round = 0
        self.message = ""
        self._fired = threading.Event()
        self._halted = threading.Event()
        """Set once a fire has stopped the instances and written `message`."""
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._gate = threading.Lock()
        self._reserved: dict[int, tuple[str, int, float]] = {}
        self._next = 0
        self._thread: threading.Thread | None = None

    @property
    def fired(self) -> bool:
        return self._fired.is_set()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._watch, name="budget-watchdog", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _watch(self) -> None:
        while not self._done.wait(self.tick_s):
            try:
                self.check()
            except Exception:  # the watchdog must outlive any one bad tick
                log.exception("budget watchdog tick failed")

    def _reserved_cost(self, now: float) -> float:
        """Launches being placed: each new instance as if it lived since its request."""
        total = 0.0
        for role, n, since in self._reserved.values():
            sheet = self.ledger.sheet(role)
            total += n * sheet.cost(self.resources[role],
                                    max(0.0, now - since) + self.lookahead_s)
        return total

    def projection(self, extra: float = 0.0) -> tuple[float, float, int]:
        now = time.time()
        spend, stopping, opened = projected_stop(self.ledger, self.lookahead_s, now)
        with self._lock:
            stopping += self._reserved_cost(now) + extra
        return spend, stopping, opened

    def check(self) -> bool:
        """One tick: fire when spend + stopping reaches the budget. True when fired."""
        if self.fired:
            return True
        spend, stopping, _ = self.projection()
        if spend + stopping >= self.budget:
            self.fire(spend, stopping)
        return self.fired

    def fire(self, spend: float, stopping: float, why: str = "") -> None:
        with self._lock:
            if self._fired.is_set():
                return
            self._fired.set()
        stopped: int | str = "?"
        try:
            stopped = self.halt()
        finally:
            self.message = (
                f"budget: stopped the run's {stopped} "
                f"instances in round {self.round} when spend ${spend:.4f} + stopping "
                f"${stopping:.4f}{why} reached the budget ${self.budget:g}")
            log.warning("%s", self.message)
            self._halted.set()

    def detail(self, timeout_s: float = 60.0) -> str:
        """`message`, once the fire that set `fired` has finished stopping (a round's
        calls fail as soon as the halt begins, before the message is written)."""
        self._halted.wait(timeout_s)
        return self.message

    @contextlib.contextmanager
    def reserve(self, role: str, n: int) -> Iterator[None]:
        """Around a launch of n instances of `role` until the ledger has them: refuse it
        (stopping the run) when they could not be stopped within the budget."""
        if self.fired:
            raise BudgetStop(self.message or "the budget watchdog stopped the run")
        sheet = self.ledger.sheet(role)
        new = n * sheet.cost(self.resources[role], self.lookahead_s)
        with self._gate:  # check and reserve at once: two launches never both slip in
            spend, stopping, _ = self.projection(new)
            if spend + stopping < self.budget:
                with self._lock:
                    key = self._next
                    self._next += 1
                    self._reserved[key] = (role, n, time.time())
        if spend + stopping >= self.budget:
            self.fire(spend, stopping, f" (with {n} {role} launches)")
            raise BudgetStop(self.message)
        try:
            yield
        finally:
            with self._lock:
                self._reserved.pop(key, None)
