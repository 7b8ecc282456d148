"""`minions plan`: a run's time and cost, forecast before anything is launched.

The forecast comes from recorded runs of the same workload (traces.py), the
simulator fitted to them (simulator.py), the platform the backend runs on
(platform.py) and the backend's own price sheet. It says which traces and
which platform figures it used, and how well the traces predict real runs:
each recorded run predicted from the others (forecast.leave_one_out).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from minions.backend import Resources
from minions.backend_tables import open_backend
from minions.config import Config, RunConfig
from minions.errors import ConfigError, TraceError
from minions.scheduling.base import load_scheduler
from minions.scheduling.forecast import (
    Check,
    Forecast,
    SeedSpread,
    forecast,
    leave_one_out,
    seed_spread,
)
from minions.scheduling.platform import (
    CPU_LEARNER,
    LearnerDevice,
    Platform,
    learner_device,
    platform_for,
)
from minions.scheduling.simulator import SimEnv, SimSettings, WorkloadModel
from minions.scheduling.traces import SHIPPED, Trace, load_traces

IGNORED_WORKLOAD_KEYS = {"env_id", "anneal_lr"}
"""Workload keys that do not change a round's cost (the rest are compared with the traces')."""
RECORDED_BEFORE = {"numpy_update": (False, "their learner took its steps through torch "
                                            "autograd, 1.5-3x slower: the learner's time "
                                            "forecast is an upper bound"),
                   "shared_trunk": (False, "their learner updated the paper's two CNNs, "
                                           "about 3x slower than one shared trunk: the "
                                           "learner's time forecast is an upper bound")}
"""Keys newer than some traces: the value those traces were recorded under, and what the
difference means (docs/design.md, "Small networks", for numpy_update; bench/learner.py cnn
for shared_trunk)."""


@dataclass(frozen=True)
class Plan:
    env_id: str
    backend: str
    prices: Pricing
    """The backend's platform and prices the forecast used."""
    scheduler: str
    max_actors: int
    target: float
    budget: float
    forecast: Forecast
    traces: list[Trace]
    trace_dir: Path
    model: WorkloadModel
    checks: list[Check]
    spread: list[SeedSpread]
    """The recorded runs' own seed-to-seed spread at each fixed actor count."""
    differences: list[str]
    """Workload keys whose value differs from the traces' (the forecast assumes theirs)."""
    notes: list[str]


def recording_hint(env_id: str, folder: Path) -> str:
    return (f"record a few short real runs of it first, e.g. for N in 1 2 4: `minions deploy "
            f"--backend local --env {env_id} --scheduler fixed --actors N --max-rounds 20 "
            f"--runs-root {folder} --run-name trace-aN`, then pass `--traces {folder}`")


def make_plan(config: Config, traces_dir: Path | None, runs: int = 200,
              vcpu_speed: float = 1.0, seed: int = 0, check_runs: int = 30) -> Plan:
    """The forecast of `config`'s run: nothing is launched."""
    run, workload = config.run, config.workload
    folder = traces_dir or SHIPPED
    try:
        traces = load_traces(folder, workload.env_id)
    except TraceError as exc:
        raise TraceError(f"{exc}. minions plan forecasts from recorded runs of the same "
                         f"workload: {recording_hint(workload.env_id, Path('runs/traces'))}"
                         ) from None
    model = WorkloadModel.fit(traces)
    steps = workload.num_envs * workload.steps_per_env
    if steps != model.steps_per_actor:
        raise ConfigError("workload", f"has actors sample {steps} env steps a round "
                          f"(num_envs x steps_per_env) where the traces' sampled "
                          f"{model.steps_per_actor}", "plan with the traces' workload, or "
                          + recording_hint(workload.env_id, Path("runs/traces")))
    from minions.workload.envs import describe

    space = describe(workload.env_id)
    prices = pricing_for(run, config.backend_options, vcpu_speed, image_obs=space.image)
    platform = prices.platform
    threshold = space.reward_threshold
    target = run.target if run.target is not None else (
        threshold if threshold is not None else model.target)
    recorded_here = platform.shared_cores and all(t.backend == run.backend for t in traces)
    settings = prices.settings(
        max_actors=run.max_actors, max_rounds=run.max_rounds, budget=run.budget,
        target=target, warm_ttl_s=run.warm_ttl_s, recorded_here=recorded_here)

    def scheduler() -> Any:
        return load_scheduler(run.scheduler, run, target, config.scheduler_options)

    scheduler()  # a bad scheduler or option fails here, before the simulation
    result = forecast(SimEnv(model, settings), scheduler, runs, seed)
    notes = []
    best = float(model.table[:, 0].max())
    if target > best:
        recorded = f"; they ran to {model.target:g}" if model.target < target else ""
        notes.append(f"the target {target:g} is above every mean reward the traces recorded "
                     f"(best {best:g}{recorded}): the reward curve is extrapolated; give "
                     f"--target {min(best, model.target):g} or record runs to {target:g}")
    if run.learner_gpus:
        notes.append(f"the GPU learner's update per sample is taken as "
                     f"{prices.learner.speedup:g}x the traces' CPU learner's, not measured: "
                     f"{prices.learner.source}")
    if not platform.shared_cores:
        notes.append("the cloud figures (cold start, transfer, vCPU speed) are published or "
                     "assumed, not validated against real cloud runs; the check below is of "
                     "the recorded (local) runs")
    return Plan(
        env_id=workload.env_id, backend=run.backend, prices=prices,
        scheduler=run.scheduler, max_actors=run.max_actors, target=float(target),
        budget=run.budget, forecast=result, traces=traces, trace_dir=folder, model=model,
        checks=leave_one_out(traces, check_runs) if check_runs else [],
        spread=seed_spread(traces),
        differences=workload_differences(dataclasses.asdict(workload), traces), notes=notes)


@dataclass(frozen=True)
class Pricing:
    """A backend's platform and what its instances cost, as the simulator bills them."""

    platform: Platform
    actor_rate: float
    """USD per second of one actor, at the size the backend bills it; likewise the learner."""
    learner_rate: float
    minimum_s: float
    granularity_s: float
    sheet: str
    learner: LearnerDevice = CPU_LEARNER
    """What the billed learner is, and how fast it updates against the traces' learner."""

    def settings(self, recorded_here: bool = False, **fields: Any) -> SimSettings:
        """SimSettings billed at these prices on this platform (`recorded_here`: the
        traces' own platform, whose launch times the simulator uses as recorded), the
        learner updating at its device's speed."""
        return SimSettings(platform=None if recorded_here else self.platform,
                           actor_rate=self.actor_rate, learner_rate=self.learner_rate,
                           minimum_s=self.minimum_s, granularity_s=self.granularity_s,
                           learner_speedup=self.learner.speedup, **fields)


def pricing_for(run: RunConfig, backend_options: dict[str, Any], vcpu_speed: float = 1.0,
                *, image_obs: bool) -> Pricing:
    """The platform of `run.backend` and its prices, asked of the backend plugin itself
    (its price sheet with `[backend.NAME.prices]` applied, the sizes it bills), and the
    learner's device (`run.learner_gpus`, for a CNN policy when `image_obs`); nothing
    is launched."""
    known = platform_for(run.backend, str(backend_options.get("capacity", "")))
    if known is None:
        raise ConfigError("--backend", f"{run.backend!r} has no platform model",
                          "the simulator knows local, azure (ACI) and aws (Fargate, "
                          "capacity FARGATE_SPOT: Fargate Spot)")
    opened = open_backend(run.backend, backend_options, Path(run.runs_root))
    actor_sheet, learner_sheet = opened.price_sheet("actor"), opened.price_sheet("learner")
    actor = opened.backend.billed_resources(Resources(run.actor_vcpus, run.actor_memory_gb))
    learner = opened.backend.billed_resources(
        Resources(run.learner_vcpus, run.learner_memory_gb, run.learner_gpus))
    return Pricing(known.with_speed(vcpu_speed), actor_sheet.rate(actor),
                   learner_sheet.rate(learner), actor_sheet.minimum_s,
                   actor_sheet.granularity_s, actor_sheet.name,
                   learner_device(run.learner_gpus, image_obs))


def workload_differences(workload: dict[str, Any], traces: list[Trace]) -> list[str]:
    """`key: yours vs traces'` for every workload key where the first trace differs."""
    theirs = traces[0].workload
    out = []
    for key, value in sorted(workload.items()):
        if key in IGNORED_WORKLOAD_KEYS or (key not in theirs and key not in RECORDED_BEFORE):
            continue
        recorded, meaning = (theirs[key], "") if key in theirs else RECORDED_BEFORE[key]
        if isinstance(value, tuple):
            value = list(value)
        if recorded != value:
            out.append(f"{key}: {value} (the traces': {recorded}"
                       + (f"; {meaning})" if meaning else ")"))
    return out


def _interval(s: Any, fmt: str) -> str:
    return f"{fmt.format(s.median)} (10-90%: {fmt.format(s.p10)} to {fmt.format(s.p90)})"


def render(plan: Plan) -> list[str]:
    """The plan as lines of text."""
    f, m, p, prices = plan.forecast, plan.model, plan.prices.platform, plan.prices
    reasons = ", ".join(f"{n} {reason}" for reason, n in sorted(f.stop_reasons.items()))
    lines = [
        f"{plan.env_id} on {plan.backend} (platform {p.name}), scheduler {plan.scheduler}, "
        f"I_max {plan.max_actors}, target {plan.target:g}, budget ${plan.budget:.2f}",
        f"  time    {_interval(f.time_s, '{:.1f} s')}",
        f"  cost    {_interval(f.cost, '${:.4f}')}",
        f"  rounds  {_interval(f.rounds, '{:.0f}')}, actors per round {f.actors.median:.1f}",
        f"  reached the target in {100 * f.reached:.0f}% of {f.runs} simulated runs "
        f"({reasons})",
        "",
        f"model: {len(plan.traces)} recorded runs of {plan.env_id} under {plan.trace_dir} "
        f"(backend {', '.join(sorted({t.backend for t in plan.traces}))}, "
        f"{m.cores if m.cores else 'unknown'} cores), actor counts "
        f"{', '.join(str(c) for c in m.counts)}",
        f"  actor call {m.free_actor_call():.3f} s for its {m.steps_per_actor} steps on a "
        f"free core, +{m.actor_call[1] * m.steps_per_actor:.3f} s for each actor per core beyond "
        f"one; learner {m.learner_call[0]:.3f} "
        f"s + {1e6 * m.learner_call[1]:.1f} us per sample; {m.bytes_per_step:.0f} bytes per "
        "step to the learner",
    ]
    if p.cold_start is None:
        lines.append(f"  platform {p.name}: cold starts {m.cold_start[0]:.2f} s + "
                     f"{m.cold_start[1]:.2f} s per actor launched, from the traces")
    else:
        lines.append(f"  platform {p.name}: cold start median {p.cold_start.median_s:g} s, "
                     f"p90 {p.cold_start.p90_s:g} s ({p.cold_start.source}); {p.source}; "
                     f"vCPU speed {p.vcpu_speed:g} x a recording core")
    minimum = (f", each instance billed at least {prices.minimum_s:g} s"
               if prices.minimum_s else "")
    lines.append(f"  prices: {prices.sheet}: actor ${prices.actor_rate * 3600:.4f}/h, "
                 f"learner ${prices.learner_rate * 3600:.4f}/h{minimum}")
    for diff in plan.differences:
        lines.append(f"  warning: your workload differs from the traces': {diff}")
    if plan.checks:
        t = sorted(abs(c.time_error) for c in plan.checks)
        c = sorted(abs(c.cost_error) for c in plan.checks if not math.isnan(c.cost_error))
        lines.append(
            f"how well the traces predict real runs (each of the {len(plan.checks)} predicted "
            "from the others, replaying its actor counts): time off by a median "
            f"{100 * t[len(t) // 2]:.0f}% (worst {100 * t[-1]:.0f}%)"
            + (f", cost by {100 * c[len(c) // 2]:.0f}% (worst {100 * c[-1]:.0f}%)" if c else ""))
    else:
        lines.append("how well the traces predict real runs: not checked (one recorded run; "
                     "record more to check)")
    if plan.spread:
        worst = max(plan.spread, key=lambda s: abs(s.worst_time_error))
        lines.append(
            "  seed luck: a recorded run's time is up to "
            f"{100 * abs(worst.worst_time_error):.0f}% from the median of the other runs at "
            f"its actor count ({worst.actors} actors: rounds "
            f"{', '.join(map(str, worst.rounds))}); no forecast from the actor count "
            "alone can be surer of one run")
    lines += [f"note: {n}" for n in plan.notes]
    return lines


def plan_json(plan: Plan) -> dict[str, Any]:
    """The forecast and what it rests on, as plain JSON values."""
    f = plan.forecast
    return {
        "env_id": plan.env_id, "backend": plan.backend,
        "platform": plan.prices.platform.name,
        "scheduler": plan.scheduler, "max_actors": plan.max_actors, "target": plan.target,
        "budget": plan.budget, "runs": f.runs, "reached": f.reached,
        "time_s": dataclasses.asdict(f.time_s), "cost": dataclasses.asdict(f.cost),
        "rounds": dataclasses.asdict(f.rounds), "actors": dataclasses.asdict(f.actors),
        "stop_reasons": f.stop_reasons,
        "traces": {"folder": str(plan.trace_dir), "runs": [t.run_id for t in plan.traces]},
        "platform_figures": dataclasses.asdict(plan.prices.platform),
        "prices": {"sheet": plan.prices.sheet, "actor_per_s": plan.prices.actor_rate,
                   "learner_per_s": plan.prices.learner_rate,
                   "minimum_s": plan.prices.minimum_s},
        "checks": [{"run_id": c.run_id, "actors": c.actors, "real_time_s": c.real_time_s,
                    "predicted_time_s": c.predicted.time_s.median, "real_cost": c.real_cost,
                    "predicted_cost": c.predicted.cost.median} for c in plan.checks],
        "seed_spread": [dataclasses.asdict(x) for x in plan.spread],
        "differences": plan.differences, "notes": plan.notes,
    }
