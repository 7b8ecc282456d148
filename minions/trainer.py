"""The round loop: the driver holds all training state; functions are stateless.

One round (architecture.md): the scheduler picks I_k, cut to what the
budget can pay for in the worst case; actors are acquired from the warm
pool and sample in parallel; they go back to the pool; the learner is
acquired and updates the policy from the streamed batch; the ledger closes
the round; a metrics line and a checkpoint are written; the run stops at
the target reward, the budget or the round limit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from tenacity import Retrying, retry_if_exception_type, stop_after_attempt

from minions import driver_mark, jsonl, plugins, rundir
from minions.backend import Backend, LaunchSpec, Resources
from minions.backend_tables import FaultInjection, OpenedBackend, open_backend
from minions.billing import Ledger
from minions.budget import (
    TERMINATE_MARGIN_S,
    BudgetStop,
    BudgetWatchdog,
    Observed,
    OpenLife,
    RoundLimits,
    largest_affordable,
    worst_case_round_cost,
)
from minions.config import Config, load_run_config, run_config_record
from minions.errors import (
    FunctionError,
    LaunchError,
    MinionsError,
    PoolClosedError,
    RunDirectoryError,
)
from minions.placement import Credentials, observe_one
from minions.pool import WarmPolicy, WarmPool, Worker
from minions.protocol import Arrays, LearnResult, LearnTask, SampleResult, SampleTask
from minions.recovery import (
    TrainingState,
    load_checkpoint,
    save_checkpoint,
    sweep_orphans,
    truncate_metrics,
)
from minions.runtime.settings import RuntimeSettings
from minions.scheduling import RoundState, Scheduler, load_scheduler
from minions.serde import content_hash, state_hash
from minions.tensorboard_log import TensorBoardLog
from minions.tls import make_run_certificate
from minions.workload.envs import describe, env_access
from minions.workload.normalize import RunningMeanStd, discounted_returns

log = logging.getLogger("minions.trainer")
T = TypeVar("T")

STOP_TARGET, STOP_BUDGET, STOP_ROUNDS, STOP_INTERRUPTED = (
    "target reached", "budget", "round limit", "interrupted")
SEED_STRIDE_ROUND, SEED_STRIDE_ACTOR = 65_537, 4096
EVAL_SEED_OFFSET = 10_000_019
"""Evaluation episodes are seeded run.seed + this + i: never a training rollout's seed."""


class StragglerCancelled(MinionsError):
    """An actor's call was cancelled at the round deadline; its slot is not retried."""


@dataclass
class RoundMetrics:
    """One line of metrics.jsonl: what the paper's scheduler state needs, and more."""

    round: int
    actors: int
    reward_mean: float | None
    episodes: int
    learner_loss: float
    kl: float
    entropy: float
    learner_time: float
    actor_time_mean: float
    actor_time_max: float
    round_time: float
    round_cost: float
    total_cost: float
    budget_left: float
    env_steps: int
    total_env_steps: int
    elapsed: float
    launch_time: float
    sample_time: float
    actor_transfer_time: float
    learner_acquire_time: float
    learn_time: float
    learner_transfer_time: float
    overhead_time: float
    warm_actors: int
    """Actors warm (kept alive or pre-warmed) when the round asked for them."""
    new_actors: int
    """Actors the round had to launch on demand, waiting for their cold start."""
    kl_coef: float
    explained_variance: float
    bytes_to_learner: int
    failed_calls: int
    """Calls or launches that failed this round and were retried on a new instance."""
    stragglers_cancelled: int = 0
    """Actors cancelled at the round deadline once the quorum had finished (billed, unused)."""
    interruptions: int = 0
    """Failed calls whose instance the platform interrupted (Spot), survived by a retry."""
    eval_reward_mean: float | None = None
    """Mean return of the deterministic evaluation after this round (None: none ran)."""
    eval_reward_std: float | None = None
    eval_episodes: int = 0
    eval_time: float = 0.0
    """Seconds the driver spent evaluating after the round (the instances idle meanwhile)."""
    learning_rate: float = 0.0
    """The learning rate of the round's update (annealed with `anneal_lr`)."""
    actors_wanted: int = 0
    """I_k the scheduler chose (cut to I_max) before the budget's bound: `actors` when
    the budget did not cut it."""
    budget_cut_reason: str = ""
    """Why the budget cut I_k below `actors_wanted` (empty when it did not)."""


@dataclass
class Slots:
    """One phase's slots (its actors, or its one learner) while they are called.

    The phase's threads (one a slot) each replace their own slot's worker and
    add to `failures` under the lock; the driver's thread marks `cancelled`.
    """

    role: str
    workers: list[Worker | None]
    """The worker each slot holds: None while one is to be launched for it."""
    attempts: int
    """Attempts each slot has left (one fewer when the joint launch failed)."""
    cancelled: set[int] = field(default_factory=set)
    """Slots cancelled at the round deadline: never retried, their result dropped."""
    failures: int = 0
    """Calls or launches that failed (each retried on a new instance)."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def failed(self) -> None:
        with self._lock:
            self.failures += 1


@dataclass(frozen=True)
class Collected:
    """The actor phase's result: the finished rollouts, slot order, and its timings."""

    results: list[SampleResult]
    actor_calls: list[float]
    """Each finished actor's call seconds, in the order of `results`."""
    new_actors: int
    """Actors launched on demand (not warm) when the phase asked for them."""
    failed_calls: int
    stragglers_cancelled: int
    started: float
    acquired: float
    released: float
    """time.perf_counter() when the phase started, had its actors and gave them back."""

    @property
    def env_steps(self) -> int:
        return sum(r.stats.env_steps for r in self.results)


@dataclass(frozen=True)
class Updated:
    """The learner phase's result: the learned state, what the call took, its timings."""

    learned: LearnResult
    learn_call: float
    """The learner's call seconds (transfer both ways and the update)."""
    bytes_to_learner: int
    failed_calls: int
    acquired: float
    finished: float
    """time.perf_counter() when the phase had its learner, and when it gave it back."""


@dataclass(frozen=True)
class PlayedRound:
    """What round `round` did: its two phases and the interruptions they survived."""

    round: int
    actors: int
    collected: Collected
    updated: Updated
    interruptions: int


@dataclass(frozen=True)
class RunTotals:
    """The run's figures once a round is closed: from the ledger and the run's clock."""

    env_steps: int
    round_cost: float
    total_cost: float
    budget_left: float
    elapsed: float


def carry_on(env_states: list[Arrays], collected: Collected, actors: int) -> None:
    """Set `env_states` to the episodes the next round goes on from: each finished
    slot's envs as its actor left them, in slot order, then the states that none of
    this round's `actors` took (kept for a later, larger round). A cancelled
    straggler's episodes are dropped with its rollout."""
    env_states[:] = [r.env_state for r in collected.results if r.env_state] \
        + env_states[actors:]


def _warn_if_not_carried(env_id: str) -> None:
    from minions.workload import carry
    from minions.workload.envs import make_env

    env = make_env(env_id)
    try:
        layer = carry.unsupported(env)
    finally:
        env.close()
    if layer is not None:
        log.warning("continue_episodes is on, but %s's layer %s cannot be carried between "
                    "rounds: its episodes restart every round (an env of your own can "
                    "define minions_state() and minions_restore(state); see "
                    "minions.workload.carry)", env_id, layer)


def round_metrics(r: PlayedRound, totals: RunTotals) -> RoundMetrics:
    """The metrics line of round `r`, from its phases' results and the run's totals."""
    c, u, stats = r.collected, r.updated, r.updated.learned.stats
    returns = [x for res in c.results for x in res.stats.episode_returns]
    slowest = int(np.argmax(c.actor_calls))  # its call less its work: the transfer
    work = c.results[slowest].stats
    launch_time, learner_acquire_time = c.acquired - c.started, u.acquired - c.released
    round_time, actor_time_max = u.finished - c.started, float(max(c.actor_calls))
    return RoundMetrics(
        round=r.round, actors=r.actors,
        reward_mean=float(np.mean(returns)) if returns else None, episodes=len(returns),
        learner_loss=stats.loss, kl=stats.kl, entropy=stats.entropy, learner_time=u.learn_call,
        actor_time_mean=float(np.mean(c.actor_calls)), actor_time_max=actor_time_max,
        round_time=round_time, round_cost=totals.round_cost, total_cost=totals.total_cost,
        budget_left=totals.budget_left, env_steps=c.env_steps,
        total_env_steps=totals.env_steps, elapsed=totals.elapsed,
        launch_time=launch_time,
        sample_time=max(x.stats.sample_seconds + x.stats.setup_seconds for x in c.results),
        actor_transfer_time=max(0.0, c.actor_calls[slowest] - work.sample_seconds
                                - work.setup_seconds),
        learner_acquire_time=learner_acquire_time, learn_time=stats.learn_seconds,
        learner_transfer_time=max(0.0, u.learn_call - stats.learn_seconds),
        overhead_time=max(0.0, round_time - launch_time - actor_time_max
                          - learner_acquire_time - u.learn_call),
        warm_actors=r.actors - c.new_actors, new_actors=c.new_actors,
        kl_coef=stats.kl_coef,
        explained_variance=stats.explained_variance
        if math.isfinite(stats.explained_variance) else 0.0,
        bytes_to_learner=u.bytes_to_learner,
        failed_calls=c.failed_calls + u.failed_calls,
        stragglers_cancelled=c.stragglers_cancelled, interruptions=r.interruptions,
    )


@dataclass
class RunSummary:
    run_id: str
    run_dir: str
    stop_reason: str
    target: float | None
    target_reached: bool
    rounds: int
    env_steps: int
    wall_seconds: float
    cost: float
    budget: float
    final_reward: float | None
    best_reward: float | None
    price_sheet: str
    fixed_cluster_cost: float
    """The same run on a fixed cluster of max_actors actor machines and a learner
    machine, billed at the same rates for the whole wall time (the paper's
    server baseline, which pays for idle time)."""
    ledger: dict[str, float] = field(default_factory=dict)
    interruptions: int = 0
    """Spot interruptions survived (their work retried on other instances)."""
    max_actors: int = 0
    """I_max the run used: the config's, cut by the backend's quota."""
    stop_on: str = "train"
    """What `target_reached` was judged on: the rounds' rewards, or the evaluations'."""
    final_eval_reward: float | None = None
    best_eval_reward: float | None = None
    """The last and best mean return of the evaluations during training (eval_every)."""
    stop_detail: str = ""
    """Why the run stopped, in numbers, when the budget stopped it (before a round:
    the budget left and the round's bound; mid-round: what the watchdog stopped)."""
    driver_cpus: int = field(default_factory=lambda: len(os.sched_getaffinity(0)))
    """CPUs the driver could use: the cores a local run's actors and learner shared
    (the simulator's contention model reads it from recorded runs)."""


@dataclass
class _Opened:
    """What `Trainer.run` has set up so far: its summary reports what is there."""

    start: float = field(default_factory=time.monotonic)
    run_dir: bool = False
    """The run folder was created (or checked): summary.json may be written there."""
    ledger: Ledger | None = None
    state: TrainingState | None = None
    stop_reason: str = STOP_ROUNDS
    stop_detail: str = ""


def new_run_id(name: str | None) -> str:
    return name or time.strftime("run-%Y%m%d-%H%M%S-") + secrets.token_hex(2)


class Trainer:
    def __init__(self, config: Config, on_round: Callable[[RoundMetrics], None] | None = None,
                 run_id: str | None = None, scheduler: Scheduler | None = None) -> None:
        """A run of `config`; with `run_id` of an existing run folder, its continuation.

        `scheduler`, when given, decides the rounds instead of `run.scheduler`'s plugin
        (scheduler training passes the scheduler it trains)."""
        self.config = config
        self.on_round = on_round
        run = config.run
        self.resuming = run_id is not None
        self.run_id = run_id or new_run_id(run.run_name)
        self.run_dir = Path(run.runs_root) / self.run_id
        self.token = secrets.token_urlsafe(32)
        self.space = describe(config.workload.env_id)  # fails fast on a bad env id
        if config.workload.continue_episodes:
            _warn_if_not_carried(config.workload.env_id)
        self.target = run.target if run.target is not None else self.space.reward_threshold
        self.scheduler = scheduler or load_scheduler(run.scheduler, run, self.target,
                                                     config.scheduler_options)
        self.backend_cls = plugins.load(plugins.BACKENDS, run.backend, Backend)  # checked early
        self.actor_resources = Resources(run.actor_vcpus, run.actor_memory_gb)
        self.learner_resources = Resources(run.learner_vcpus, run.learner_memory_gb,
                                           run.learner_gpus)
        self.certificate = (make_run_certificate(self.run_id, run.max_lifetime_s)
                            if run.tls or self.backend_cls.serves_public else None)
        self.max_actors = run.max_actors
        """I_max: the config's, cut to what the backend's quotas allow."""
        self.actor_billed, self.learner_billed = self.actor_resources, self.learner_resources
        """The sizes the platform bills for them (set when the backend is opened)."""
        self.interruptions = 0
        """Failed calls whose instance the platform interrupted (e.g. Fargate Spot)."""
        self._lock = threading.Lock()
        self._last_state = RoundState(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, run.budget, run.max_actors)
        """The state the scheduler decided the current round from."""
        self.obs_rms = RunningMeanStd(self.space.obs_shape)
        self.ret_rms = RunningMeanStd(())
        self.summary: RunSummary | None = None
        """Set when `run` ends, however it ends (None while it runs, or if it never did)."""
        self.faults: FaultInjection | None = None
        """The [backend.NAME.faults] plan, read when the backend is opened."""
        self.watchdog: BudgetWatchdog | None = None
        """The budget watchdog, started once the pool is open."""
        self.stop_detail = ""
        """The numbers behind a budget stop (RunSummary.stop_detail)."""

    @classmethod
    def resume(cls, run_dir: Path, run_overrides: dict[str, Any] | None = None,
               on_round: Callable[[RoundMetrics], None] | None = None) -> Trainer:
        """Continue the run in `run_dir` from its last checkpoint (`--resume`)."""
        run_dir = Path(run_dir)
        if run_dir.is_dir():  # its config.json says what to run: read only the user's own
            rundir.check_private(run_dir)
        config, run_id = load_run_config(run_dir, {**(run_overrides or {}),
                                                   "runs_root": str(run_dir.parent)})
        if run_dir.name != run_id:
            raise RunDirectoryError(f"{run_dir} holds run {run_id!r}; resume it from "
                                    f"{run_dir.parent / run_id}")
        return cls(config, on_round, run_id=run_id)

    # ------------------------------------------------------------------ plumbing
    def _spec(self, role: str) -> LaunchSpec:
        """What a function of `role` needs, all of it built here: a backend adds only
        where the runtime listens."""
        run = self.config.run
        actor = role == "actor"
        env_modules, env_path = env_access(self.config.workload.env_id)
        faults = self.faults.for_instance(role) if self.faults else None
        settings = RuntimeSettings(
            token=self.token, run_id=self.run_id, role=role,
            # torch threads: the vCPUs the platform really gives (and bills)
            threads=max(1, int((self.actor_billed if actor else self.learner_billed).vcpus)),
            idle_limit_s=run.idle_limit_s, max_lifetime_s=run.max_lifetime_s,
            call_timeout_s=run.call_timeout_s, faults=faults or "",
            env_modules=env_modules, env_path=env_path,  # the only modules it may import
            tls_cert=self.certificate.cert_pem.decode() if self.certificate else "",
            tls_key=self.certificate.key_pem.decode() if self.certificate else "")
        return LaunchSpec(
            run_id=self.run_id, role=role,
            resources=self.actor_resources if actor else self.learner_resources,
            environment=settings.to_env(), secrets=settings.secrets(),
            expires_at=time.time() + run.max_lifetime_s,
        )

    def _limits(self, ledger: Ledger) -> RoundLimits:
        """The round's limits: the run's measured phase times where it has any, the
        timeouts before; every instance capped at its hard lifetime."""
        run = self.config.run
        return Observed.from_ledger(ledger).limits(
            run.launch_timeout_s, run.call_timeout_s, run.call_retries, run.max_lifetime_s)

    def _affordable_actors(self, ledger: Ledger, wanted: int, warm: int,
                           reserve: float = 0.0, warm_learners: int = 0) -> int:
        """I_k cut so the round's worst case fits the budget left (minus `reserve`)."""
        return self._budget_plan(ledger, wanted, warm, reserve, warm_learners)[0]

    def _budget_plan(self, ledger: Ledger, wanted: int, warm: int, reserve: float = 0.0,
                     warm_learners: int = 0) -> tuple[int, str]:
        """I_k cut to the budget, and (when it is cut) why, in numbers. A candidate below
        the warm actors is priced with the surplus stopped (`_plan` trims them)."""
        open_ = sorted(ledger.open_lives(), key=lambda life: life.requested_at)
        limits = self._limits(ledger)
        left = self.config.run.budget - ledger.total() - reserve
        actor_sheet, learner_sheet = ledger.sheet("actor"), ledger.sheet("learner")

        def bound(actors: int) -> float:
            surplus = max(0, warm - actors)  # the oldest warm actors are trimmed
            lives = []
            for life in open_:
                if surplus and life.role == "actor":
                    surplus -= 1
                    continue
                lives.append(OpenLife(life.resources, life.life_seconds,
                                      ledger.sheet(life.role)))
            return worst_case_round_cost(actor_sheet, lives, self.actor_billed,
                                         self.learner_billed, actors, min(warm, actors),
                                         limits, learner_sheet, warm_learners)

        actors = largest_affordable(wanted, left, bound)
        if actors >= wanted:
            return actors, ""
        why = (f"budget left ${left:.4f} < the bound of a {wanted}-actor round "
               f"${bound(wanted):.4f} ({limits.describe()})")
        if actors >= 1:
            why += f"; {actors} actors fit (${bound(actors):.4f})"
        return actors, why

    def _measure_launches(self, pool: WarmPool, ledger: Ledger, wanted: int) -> None:
        """Before a round the timeouts cut (no launch measured yet): start its instances
        now and measure their cold starts, so its bound uses them, not the launch timeout
        (the watchdog guards what they cost)."""
        if self.config.run.keep_warm == 0 or self.config.run.warm_ttl_s <= 0:
            return
        observed = Observed.from_ledger(ledger)
        if all(role in observed.launch_s for role in ("actor", "learner")):
            return
        warm = pool.warm_count("actor")
        if wanted > warm:
            pool.prewarm("actor", wanted - warm)
        if pool.warm_count("learner") == 0:
            pool.prewarm("learner")
        pool.join_prewarm()

    # ------------------------------------------------------------------ the run
    def _open_run_dir(self) -> None:
        """Create the run folder 0700 (or check a resumed one is the user's alone) and fail
        early if it is unwritable."""
        driver = driver_mark.running(self.run_dir)
        if driver is not None and driver != os.getpid():
            raise RunDirectoryError(
                f"run {self.run_id} is being driven by process {driver} right now; let it "
                f"finish or stop it (kill {driver}: its instances are stopped on the way "
                "out) before resuming it")
        if not self.resuming and (self.run_dir / "config.json").exists():
            raise RunDirectoryError(
                f"{self.run_dir} already holds a run; continue it with `minions deploy --resume "
                f"{self.run_dir}`, or pick another --run-name")
        rundir.open_run_dir(self.run_dir)
        try:
            probe = self.run_dir / ".writable"
            rundir.open_private(probe, "w").close()
            probe.unlink()
        except OSError as exc:
            raise RunDirectoryError(
                f"cannot write the run folder {self.run_dir}: {exc.strerror}; pass --runs-root "
                "with a folder you can write") from exc
        driver_mark.mark(self.run_dir)
        if not self.resuming:
            rundir.write_private(self.run_dir / "config.json", json.dumps(
                run_config_record(self.config, self.run_id), indent=2, default=str))

    def _initial_state(self) -> TrainingState:
        """The checkpoint of a resumed run, or round 0 of a new one."""
        cfg, run = self.config.workload, self.config.run
        if self.resuming:
            state = load_checkpoint(self.run_dir, cfg.to_json())
            truncate_metrics(self.run_dir / "metrics.jsonl", state.round if state else 0)
            if state is not None:
                self.scheduler.load_state_dict(state.scheduler)
                log.warning("resuming %s after round %d", self.run_id, state.round)
                return state
        import torch  # here: the backend opened first, so its instances start meanwhile

        from minions.workload.policy import ActorCritic
        from minions.workload.state import weights_to_arrays

        torch.manual_seed(run.seed)
        model = ActorCritic.for_workload(self.space, cfg)
        return TrainingState(
            round=0, env_steps=0, weights=weights_to_arrays(model),
            # a fresh Adam holds no state yet; building one here would import torch._dynamo
            # (1-3 s of the driver's start) for an empty dict
            optimizer={},
            kl_coef=cfg.kl_coef,
            round_state=RoundState(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, run.budget, self.max_actors),
            obs_rms=RunningMeanStd(self.space.obs_shape), ret_rms=RunningMeanStd(()))

    def run(self) -> RunSummary:
        """Train round after round until the target, the budget or the round limit.

        Everything is opened on an ExitStack entered before any I/O, so an error or a
        Ctrl-C anywhere, the setup included, closes what was opened, terminates what
        is left running and still writes the summary (`self.summary`, summary.json).
        """
        with contextlib.ExitStack() as stack:
            opened = _Opened()
            stack.push(lambda _type, exc, _tb: self._summarize(opened, exc))
            pool, ledger, s = self._set_up(opened, stack)
            opened.stop_reason = self._train(pool, ledger, s, opened.start)
        assert self.summary is not None
        return self.summary

    def _set_up(self, opened: _Opened, stack: contextlib.ExitStack
                ) -> tuple[WarmPool, Ledger, TrainingState]:
        """Open the run folder, the backend, the ledger and the pool (each closed by
        `stack`), remove what earlier drivers left, and load the state to start from."""
        run = self.config.run
        self._open_run_dir()
        opened.run_dir = True
        opened_backend = open_backend(run.backend, self.config.backend_options,
                                      Path(run.runs_root), self.run_id, self.run_dir)
        backend = opened_backend.backend
        self.faults = opened_backend.section.faults
        stack.callback(self._close_backend, backend)
        ledger = opened.ledger = self._ledger(opened_backend)
        if self.resuming:
            live = {h.instance_id for h in backend.find(self.run_id)}
            ledger.recover(live, run.max_lifetime_s + TERMINATE_MARGIN_S)
        sweep_orphans(backend, ledger, self.run_id)  # gc on start
        self._fit_to(backend)
        credentials = Credentials(self.token,
                                  self.certificate.cert_pem if self.certificate else None)
        pool = WarmPool(backend, ledger, self._spec, credentials,
                        WarmPolicy(run.keep_warm, run.warm_ttl_s),
                        run.launch_timeout_s, run.call_timeout_s)
        stack.callback(pool.close)
        watchdog = self.watchdog = BudgetWatchdog(
            ledger, run.budget, pool.halt,
            {"actor": self.actor_billed, "learner": self.learner_billed})
        pool.gate = watchdog
        watchdog.start()
        stack.callback(watchdog.close)  # before pool.close: the run's own cleanup is no stop
        s = opened.state = self._initial_state()
        self.obs_rms, self.ret_rms = s.obs_rms, s.ret_rms
        opened.start = time.monotonic() - s.elapsed
        return pool, ledger, s

    def _ledger(self, opened: OpenedBackend) -> Ledger:
        """The run's ledger, billing each role by its (overridden) price sheet."""
        sheets = {role: opened.price_sheet(role) for role in ("actor", "learner")}
        return Ledger(sheets["actor"], self.run_dir / "ledger.jsonl", sheets)

    def _fit_to(self, backend: Backend) -> None:
        """Take the sizes the backend bills, and cut I_max to its quota."""
        self.actor_billed = backend.billed_resources(self.actor_resources)
        self.learner_billed = backend.billed_resources(self.learner_resources)
        quota = backend.max_instances(self.actor_resources)
        if quota is not None and quota - 1 < self.max_actors:  # one slot for the learner
            self.max_actors = max(1, quota - 1)
            log.warning("the backend's quota allows %d instances: I_max cut from %d to %d",
                        quota, self.config.run.max_actors, self.max_actors)

    def _close_backend(self, backend: Backend) -> None:
        """Terminate what the run still has running (launches a Ctrl-C cut short too),
        then close the backend."""
        try:
            leftovers = backend.find(self.run_id)
            if leftovers:
                log.warning("stopping %d leftover instances", len(leftovers))
                backend.stop(leftovers)
        finally:
            backend.close()

    def _summarize(self, opened: _Opened, exc: BaseException | None) -> None:
        """Set `self.summary` from what the run got to, and write it to summary.json
        once the run folder is the run's (never into a folder that was refused, and
        not over a resumed run's summary before its checkpoint was even loaded)."""
        run, s, ledger = self.config.run, opened.state, opened.ledger
        stop_reason = (STOP_INTERRUPTED if isinstance(exc, KeyboardInterrupt)
                       else opened.stop_reason if exc is None else f"error: {exc}")
        wall = time.monotonic() - opened.start
        rewards = s.rewards if s is not None else []
        evals = s.eval_rewards if s is not None else []
        detail = self.stop_detail if stop_reason == STOP_BUDGET else ""
        self.summary = RunSummary(
            run_id=self.run_id, run_dir=str(self.run_dir), stop_reason=stop_reason,
            stop_detail=detail,
            target=self.target, target_reached=stop_reason == STOP_TARGET,
            rounds=s.round if s is not None else 0, env_steps=s.env_steps if s is not None else 0,
            wall_seconds=wall, cost=ledger.total() if ledger else 0.0, budget=run.budget,
            final_reward=rewards[-1] if rewards else None,
            best_reward=max(rewards) if rewards else None,
            price_sheet=self._price_sheet_name(ledger),
            fixed_cluster_cost=self._cluster_rate(ledger) * wall,
            ledger=ledger.summary() if ledger else {}, interruptions=self.interruptions,
            max_actors=self.max_actors, stop_on=run.stop_on,
            final_eval_reward=evals[-1] if evals else None,
            best_eval_reward=max(evals) if evals else None,
        )
        if opened.run_dir and not (self.resuming and s is None):  # keep the earlier one
            rundir.write_private(self.run_dir / "summary.json",
                                 json.dumps(asdict(self.summary), indent=2))
        if opened.run_dir:
            driver_mark.clear(self.run_dir)

    def _price_sheet_name(self, ledger: Ledger | None) -> str:
        if ledger is None:
            return ""
        sheets = {role: ledger.sheet(role).name for role in ("actor", "learner")}
        return ledger.prices.name if len(set(sheets.values())) == 1 else \
            "; ".join(f"{role}s: {name}" for role, name in sheets.items())

    def _cluster_rate(self, ledger: Ledger | None) -> float:
        """What a second of the fixed cluster costs: max_actors actor machines and a
        learner machine, at on-demand rates whatever capacity the actors used."""
        if ledger is None:
            return 0.0
        return (self.max_actors * ledger.prices.rate(self.actor_billed)
                + ledger.sheet("learner").rate(self.learner_billed))

    def _train(self, pool: WarmPool, ledger: Ledger, s: TrainingState, start: float) -> str:
        """The round loop, from the round after `s`, with the TensorBoard log open
        around it (unless turned off); returns why it stopped."""
        if not self.config.run.tensorboard:
            return self._rounds(pool, ledger, s, start, None)
        with TensorBoardLog(self.run_dir, s.env_steps if self.resuming else None) as tb:
            return self._rounds(pool, ledger, s, start, tb)

    def _rounds(self, pool: WarmPool, ledger: Ledger, s: TrainingState, start: float,
                tb: TensorBoardLog | None) -> str:
        run = self.config.run
        metrics_path = self.run_dir / "metrics.jsonl"
        for k in range(s.round + 1, run.max_rounds + 1):
            if self.watchdog is not None:
                self.watchdog.round = k
                if self.watchdog.fired:  # between rounds (an evaluation, say)
                    self.stop_detail = self.watchdog.detail()
                    return STOP_BUDGET
            pool.reap()
            self._last_state = s.round_state
            wanted = min(self.scheduler.decide(s.round_state), self.max_actors)
            try:
                actors, cut = self._plan(pool, ledger, wanted)
            except (BudgetStop, PoolClosedError):
                if self.watchdog is None or not self.watchdog.fired:
                    raise
                self.stop_detail = self.watchdog.detail()
                return STOP_BUDGET
            if actors < 1:
                self.stop_detail = f"budget: not starting round {k}: {cut}"
                log.warning("%s", self.stop_detail)
                return STOP_BUDGET
            if cut:
                log.warning("round %d: I_k cut from %d to %d by the budget: %s",
                            k, wanted, actors, cut)
            cost_before = ledger.total()
            try:
                played, s.weights, s.optimizer, s.kl_coef = self._round(
                    k, actors, pool, ledger, s.weights, s.optimizer, s.kl_coef, s.env_states)
            except (BudgetStop, PoolClosedError, FunctionError, LaunchError):
                if self.watchdog is None or not self.watchdog.fired:
                    raise
                self.stop_detail = self.watchdog.detail()
                return STOP_BUDGET
            s.round, s.env_steps = k, s.env_steps + played.collected.env_steps
            total_cost = ledger.total()
            s.elapsed = time.monotonic() - start
            m = round_metrics(played, RunTotals(s.env_steps, total_cost - cost_before, total_cost,
                                                run.budget - total_cost, s.elapsed))
            m.learning_rate = self.config.workload.learning_rate_at(k, run.max_rounds)
            m.actors_wanted, m.budget_cut_reason = wanted, cut
            if m.reward_mean is not None:
                s.rewards.append(m.reward_mean)
            s.round_state = RoundState(
                k, m.learner_loss,
                m.reward_mean if m.reward_mean is not None else s.round_state.reward,
                m.kl, m.learner_time, m.actor_time_mean, m.round_time, m.budget_left,
                self.max_actors)
            s.scheduler = self.scheduler.state_dict()
            if run.eval_every and k % run.eval_every == 0:
                m = self._evaluate(m, s)
            jsonl.append(metrics_path, asdict(m))
            if tb is not None:
                tb.round(m)
            if k % run.checkpoint_every == 0:
                save_checkpoint(self.run_dir, self.run_id, self.config.workload.to_json(), s)
            if self.on_round:
                self.on_round(m)
            judged = m.eval_reward_mean if run.stop_on == "eval" else m.reward_mean
            if self.target is not None and judged is not None and judged >= self.target:
                return STOP_TARGET
        return STOP_ROUNDS

    def _plan(self, pool: WarmPool, ledger: Ledger, wanted: int) -> tuple[int, str]:
        """I_k for the round: `wanted` cut to the budget's bound, and why it was cut. When
        the launch timeouts cut it, the round's instances are started first and the bound
        recomputed with their measured cold starts; warm actors beyond I_k are stopped."""
        warm = pool.warm_count("actor")
        actors, cut = self._budget_plan(ledger, wanted, warm,
                                        warm_learners=pool.warm_count("learner"))
        if actors < wanted:
            self._measure_launches(pool, ledger, wanted)
            warm = pool.warm_count("actor")
            actors, cut = self._budget_plan(ledger, wanted, warm,
                                            warm_learners=pool.warm_count("learner"))
        if 1 <= actors < warm:
            pool.trim("actor", actors)
        return actors, cut

    def _evaluate(self, m: RoundMetrics, s: TrainingState) -> RoundMetrics:
        """Play `eval_episodes` deterministic episodes with the policy the next round
        starts from (its statistics included), in the driver; the same seeds every
        time, so the curve compares policies, not episodes."""
        from minions.evaluation import evaluate
        from minions.inference import Policy

        run = self.config.run
        started = time.perf_counter()
        policy = Policy.from_weights(self.config.workload, self.space, s.weights)
        result = evaluate(policy, episodes=run.eval_episodes, seed=run.seed + EVAL_SEED_OFFSET)
        s.eval_rewards.append(result.mean)
        return dataclasses.replace(m, eval_reward_mean=result.mean, eval_reward_std=result.std,
                                   eval_episodes=len(result.returns),
                                   eval_time=time.perf_counter() - started)

    def _round(
        self, k: int, actors: int, pool: WarmPool, ledger: Ledger, weights: Arrays,
        optimizer_state: Arrays, kl_coef: float, env_states: list[Arrays],
    ) -> tuple[PlayedRound, Arrays, Arrays, float]:
        """Round k: collect rollouts on `actors` actors, pre-warm the next round's, and
        update the policy on the learner. Returns what the round did and the state the
        next round starts from (its weights carrying the running statistics);
        `env_states` (the episodes carried between rounds) is updated in place."""
        interruptions_before = self.interruptions
        collected = self._collect(k, actors, pool, ledger, weights, env_states)
        carry_on(env_states, collected, actors)
        if k < self.config.run.max_rounds:
            self._prewarm_next_round(pool, ledger)
        from minions.workload.rollout import concat_rollouts  # torch is loaded by now

        batch = concat_rollouts([r.rollout for r in collected.results])
        updated = self._update(k, batch, pool, ledger, weights, optimizer_state, kl_coef)
        played = PlayedRound(k, actors, collected, updated,
                             self.interruptions - interruptions_before)
        learned = updated.learned
        return (played, self._fold_statistics(batch, learned.weights), learned.optimizer,
                learned.stats.kl_coef)

    def _collect(self, k: int, actors: int, pool: WarmPool, ledger: Ledger,
                 weights: Arrays, env_states: list[Arrays]) -> Collected:
        """The actor phase: start the learner's cold start if none is warm (it overlaps
        this phase), acquire the actors, sample on each (`_sample`) and release them."""
        started = time.perf_counter()
        if pool.warm_count("learner") == 0:
            pool.prewarm("learner")
        slots = self._acquire_all(pool, "actor", actors)
        acquired = time.perf_counter()
        cold = sum(1 for w in slots.workers if w is None or w.ready_seconds > 0)
        try:
            finished = self._sample(k, pool, ledger, slots, weights, env_states)
        finally:
            pool.release([w for w in slots.workers if w is not None])
        released = time.perf_counter()
        actor_calls = [w.client.last.call_seconds for slot, _ in finished
                       if (w := slots.workers[slot]) is not None]
        return Collected(
            results=[r for _, r in finished], actor_calls=actor_calls, new_actors=cold,
            failed_calls=slots.failures, stragglers_cancelled=len(slots.cancelled),
            started=started, acquired=acquired, released=released)

    def _sample(self, k: int, pool: WarmPool, ledger: Ledger, slots: Slots,
                weights: Arrays, env_states: list[Arrays]) -> list[tuple[int, SampleResult]]:
        """Sample a rollout in every slot at once, each with its own seed (slot i going
        on from the episodes of `env_states[i]`, if there is one), retrying a failed
        call on a new instance; past the round deadline, cut the stragglers.
        Returns the slots that finished, with their results."""
        cfg, run = self.config.workload, self.config.run
        weights_hash = content_hash(weights)

        def sample(slot: int) -> SampleResult:
            seed = run.seed * 1_000_003 + k * SEED_STRIDE_ROUND + slot * SEED_STRIDE_ACTOR
            task = SampleTask(cfg, weights_hash, None, seed, cfg.num_envs, cfg.steps_per_env,
                              env_states[slot] if slot < len(env_states) else None)
            return self._with_retries(pool, ledger, slots, slot,
                                      lambda w: w.client.sample(task, weights))

        actors = len(slots.workers)
        with ThreadPoolExecutor(max_workers=actors) as executor:
            futures = [executor.submit(sample, slot) for slot in range(actors)]
            try:
                self._cut_stragglers(futures, slots)
            except BaseException:
                # a Ctrl-C or SIGTERM: the executor's exit waits for every thread, so
                # cancel their calls rather than wait out the round
                self._cancel_all(slots)
                raise
            return [(slot, f.result()) for slot, f in enumerate(futures)
                    if slot not in slots.cancelled]

    @staticmethod
    def _cancel_all(slots: Slots) -> None:
        """Cancel every slot's Sample call in flight; none is retried."""
        for slot, worker in enumerate(slots.workers):
            slots.cancelled.add(slot)
            if worker is not None:
                worker.client.cancel()

    def _update(self, k: int, batch: Arrays, pool: WarmPool, ledger: Ledger, weights: Arrays,
                optimizer_state: Arrays, kl_coef: float) -> Updated:
        """The learner phase: acquire the learner (pre-warmed during the actor phase),
        run the PPO update on `batch` from the round's state, retrying a failed call on
        a new instance, and release it."""
        cfg, run = self.config.workload, self.config.run
        if cfg.anneal_lr:  # the learner builds its Adam from the task's learning_rate
            cfg = dataclasses.replace(cfg, learning_rate=cfg.learning_rate_at(k, run.max_rounds))
        task = LearnTask(cfg, state_hash(weights, optimizer_state), None, None, batch, kl_coef,
                         seed=run.seed * 1_000_003 + k)
        slots = self._acquire_all(pool, "learner", 1)
        acquired = time.perf_counter()
        try:
            learned: LearnResult = self._with_retries(
                pool, ledger, slots, 0, lambda w: w.client.learn(task, weights, optimizer_state))
        finally:
            pool.release([w for w in slots.workers if w is not None])
        learner = slots.workers[0]
        assert learner is not None
        return Updated(learned=learned, learn_call=learner.client.last.call_seconds,
                       bytes_to_learner=learner.client.last.bytes_sent,
                       failed_calls=slots.failures, acquired=acquired,
                       finished=time.perf_counter())

    def _fold_statistics(self, batch: Arrays, weights: Arrays) -> Arrays:
        """Fold the round's raw observations and discounted returns into the running
        statistics, and put them in the weights the next round's functions get."""
        cfg = self.config.workload
        if not (cfg.normalize_obs or cfg.scale_rewards):
            return weights
        weights = dict(weights)
        if cfg.normalize_obs:
            self.obs_rms.update(batch["obs"].reshape(-1, *self.space.obs_shape))
            weights["obs_mean"] = self.obs_rms.mean.astype(np.float32)
            weights["obs_var"] = self.obs_rms.var.astype(np.float32)
        if cfg.scale_rewards:
            self.ret_rms.update(discounted_returns(batch["rewards"], batch["dones"], cfg.gamma))
            weights["ret_var"] = np.array([self.ret_rms.var], np.float32).reshape(1)
        return weights

    def _prewarm_next_round(self, pool: WarmPool, ledger: Ledger) -> None:
        """Predictive pre-warming: start the actors forecast for the next round now, so
        their cold start overlaps the learner; stop warm actors beyond the forecast.

        Launches only what the budget covers in the worst case, on top of every
        relaunch the current round's learner phase may still need.
        """
        if not self.config.run.prewarm or self.config.run.keep_warm == 0:
            return
        forecast = max(1, min(self.scheduler.forecast(self._last_state), self.max_actors))
        pool.trim("actor", forecast)
        warm = pool.warm_count("actor")
        if forecast <= warm:
            return
        limits = self._limits(ledger)
        learner_phase = (1 + limits.call_retries) * ledger.sheet("learner").cost(
            self.learner_billed, limits.horizon_s)
        forecast = self._affordable_actors(ledger, forecast, warm, reserve=learner_phase)
        if forecast > warm:
            pool.prewarm("actor", forecast - warm)

    def _note_interruption(self, pool: WarmPool, worker: Worker) -> None:
        """Count a failed call whose instance the platform says was interrupted (Spot)."""
        try:
            seen = observe_one(pool.backend, worker.handle)
        except Exception as exc:  # an observe must not hide the call's own failure
            log.debug("observing %s after a failed call: %s", worker.instance_id, exc)
            return
        if seen.interrupted:
            with self._lock:
                self.interruptions += 1

    def _cut_stragglers(self, futures: list[Future[SampleResult]], slots: Slots) -> None:
        """Wait for the actors; past the round deadline, once the quorum has finished,
        cancel the rest. A cancelled actor's rollout is dropped whole, never retried."""
        run, actors, cancelled = self.config.run, len(futures), slots.cancelled
        if run.round_deadline_s is None or run.quorum >= 1.0:
            wait(futures)
            return
        need = max(1, math.ceil(run.quorum * actors))
        deadline = time.monotonic() + run.round_deadline_s
        while True:
            done = [f for f in futures if f.done()]
            if len(done) == actors or any(f.exception() is not None for f in done):
                return  # all in, or a slot out of retries: the round fails as without a quorum
            now = time.monotonic()
            if len(done) >= need and now >= deadline:
                break
            wait([f for f in futures if not f.done()], return_when=FIRST_COMPLETED,
                 timeout=max(0.0, deadline - now) if len(done) >= need else None)
        for slot, f in enumerate(futures):
            if not f.done():
                cancelled.add(slot)
                worker = slots.workers[slot]
                if worker is not None:
                    worker.client.cancel()
        log.warning("round deadline: %d of %d actors finished, %d cancelled",
                    actors - len(cancelled), actors, len(cancelled))
        wait(futures)

    def _acquire_all(self, pool: WarmPool, role: str, n: int) -> Slots:
        """Acquire n workers at once, as n slots with the attempts each has left.

        If the launch fails, that was every slot's first attempt (one failure):
        the slots come back empty and `_with_retries` launches one for each.
        """
        attempts = 1 + self.config.run.call_retries
        try:
            return Slots(role, list(pool.acquire(role, n)), attempts)
        except LaunchError as exc:
            if attempts == 1:
                raise
            log.warning("%s; launching %s instances one by one", exc, role)
            return Slots(role, [None] * n, attempts - 1, failures=1)

    def _check_budget(self) -> None:
        """Raise BudgetStop once the budget watchdog has stopped the run: no retry then."""
        if self.watchdog is not None and self.watchdog.fired:
            raise BudgetStop(self.watchdog.message)

    def _call_unless_halted(self, pool: WarmPool, slots: Slots, slot: int, worker: Worker,
                            call: Callable[[Worker], T]) -> T:
        """`call(worker)`; a failure once the budget watchdog has stopped the run (a
        cancelled call, a closed channel) raises BudgetStop, never retried."""
        try:
            return call(worker)
        except Exception as exc:
            if self.watchdog is None or not self.watchdog.fired:
                raise
            slots.workers[slot] = None
            pool.release([worker], healthy=False)
            raise BudgetStop(self.watchdog.message) from exc

    def _with_retries(self, pool: WarmPool, ledger: Ledger, slots: Slots, slot: int,
                      call: Callable[[Worker], T]) -> T:
        """Run `call` on the slot's worker; if the call or a launch fails, drop that
        instance and retry on a new one, with the attempts the slot has left.

        A failed call's partial data is never used: a stream is assembled
        whole or raises. The slot ends holding the worker that answered; a slot
        cancelled at the round deadline raises StragglerCancelled, unretried.
        """
        for attempt in Retrying(retry=retry_if_exception_type((FunctionError, LaunchError)),
                                stop=stop_after_attempt(slots.attempts),
                                reraise=True):
            with attempt:
                if slot in slots.cancelled:
                    raise StragglerCancelled(f"slot {slot} was cancelled at the round deadline")
                self._check_budget()
                worker = slots.workers[slot]
                if worker is None:
                    try:
                        worker = slots.workers[slot] = pool.acquire(slots.role, 1)[0]
                    except LaunchError:
                        slots.failed()
                        raise
                try:
                    result = self._call_unless_halted(pool, slots, slot, worker, call)
                except FunctionError as exc:
                    slots.workers[slot] = None
                    self._note_interruption(pool, worker)
                    pool.release([worker], healthy=False)
                    if slot in slots.cancelled:
                        raise StragglerCancelled(str(exc)) from exc
                    slots.failed()
                    log.warning("%s; retrying on a new instance", exc)
                    raise
                ledger.busy(worker.instance_id, worker.client.last.call_seconds)
                return result
        raise AssertionError("unreachable: tenacity re-raises the last failure")
