"""The report's plots: one matplotlib Figure per question, one or several runs overlaid.

Figures are built with `matplotlib.figure.Figure` (Agg when saved), never with
pyplot, so no window, global state or display is involved. Runs overlay on the
same axes in their own colour; plots where overlaying would hide things (the
stacked round phases, the instance timeline) get one panel per run instead.

Time on the ledger's plots (cost, timeline) is the ledger's wall clock, shown
as seconds since the run's first launch; time on the metrics plots is the
run's own elapsed time (`elapsed`, which continues across resumes).
"""

from __future__ import annotations

import io
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import Formatter, FuncFormatter, MaxNLocator
from matplotlib.typing import LineStyleType

from minions.results.runfolder import InstanceRecord, RunFolder

RUN_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
               "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
ROLE_COLOURS = {"actor": "#1f77b4", "learner": "#d62728"}
IDLE_COLOURS = {"actor": "#aec7e8", "learner": "#f4b6b6"}
STARTING_COLOUR, UP_COLOUR, OTHER_ROLE_COLOUR = "#9e9e9e", "#c5b0d5", "#8c564b"
DPI = 100


@dataclass(frozen=True)
class Phase:
    label: str
    keys: tuple[str, ...]
    colour: str


PHASES = (
    Phase("actor launch (cold starts, acquiring)", ("launch_time",), "#7f7f7f"),
    Phase("sample (slowest actor)", ("sample_time",), "#1f77b4"),
    Phase("transfer (actor + learner)", ("actor_transfer_time", "learner_transfer_time"),
          "#ff7f0e"),
    Phase("learner start (waiting for it)", ("learner_acquire_time",), "#bcbd22"),
    Phase("learn (PPO update)", ("learn_time",), "#d62728"),
    Phase("overhead (driver)", ("overhead_time",), "#9467bd"),
    Phase("evaluation (driver, after the round)", ("eval_time",), "#17becf"),
)
"""A round's time, in the order it is spent. `learner_acquire_time` is kept apart
from `learn_time`: it is waiting for the learner (its cold start when it was not
warm), not learning."""


@dataclass(frozen=True)
class Plot:
    """One figure of the report: `name` is its PNG's file name (without .png)."""

    name: str
    title: str
    caption: str
    figure: Figure

    def png(self) -> bytes:
        buffer = io.BytesIO()
        self.figure.savefig(buffer, format="png", dpi=DPI, facecolor="white")
        return buffer.getvalue()


def run_colour(index: int) -> str:
    return RUN_COLOURS[index % len(RUN_COLOURS)]


class MoneyFormatter(Formatter):
    """USD tick labels with as many decimals as the tick step needs ($0.0002, $0.0004)."""

    def __init__(self) -> None:
        self.decimals = 2

    def set_locs(self, locs: list[float]) -> None:
        super().set_locs(locs)
        steps = [abs(b - a) for a, b in itertools.pairwise(locs) if b != a]
        step = min(steps) if steps else abs(locs[0]) if len(locs) else 1.0
        self.decimals = max(0, min(8, -math.floor(math.log10(step)) + 1)) if step else 2
        if step and math.isclose(round(step, self.decimals - 1), step):  # 0.0002, not 0.00020
            self.decimals = max(0, self.decimals - 1)

    def __call__(self, x: float, pos: int | None = None) -> str:
        return f"${x:,.{self.decimals}f}" if x else "$0"


def _style(ax: Axes) -> None:
    ax.grid(True, alpha=0.3)
    ax.spines[["top", "right"]].set_visible(False)


def _points(xs: Sequence[float | None], ys: Sequence[float | None]
            ) -> tuple[list[float], list[float]]:
    """The (x, y) pairs where both are known."""
    pairs = [(x, y) for x, y in zip(xs, ys, strict=True) if x is not None and y is not None]
    return [x for x, _ in pairs], [y for _, y in pairs]


def _labels(runs: Sequence[RunFolder]) -> list[str]:
    """Legend labels, unique even when two folders hold runs of the same id."""
    labels = [r.label for r in runs]
    return [f"{label} [{runs[i].path.parent.name}/{runs[i].path.name}]"
            if labels.count(label) > 1 else label for i, label in enumerate(labels)]


def reward_plot(runs: Sequence[RunFolder]) -> Plot:
    """Mean episode reward per round against env steps, wall time and cost."""
    fig = Figure(figsize=(15, 4.6 + 0.25 * ((len(runs) * 2 + 1) // 4)), layout="constrained")
    axes = fig.subplots(1, 3, sharey=True)
    x_axes = (("total_env_steps", "env steps"), ("elapsed", "wall time (s)"),
              ("total_cost", "cost (USD)"))
    labels, has_eval, top = _labels(runs), False, -math.inf
    for i, run in enumerate(runs):
        rewards, evals = run.column("reward_mean"), run.column("eval_reward_mean")
        top = max([top, *[r for r in rewards + evals if r is not None]])
        for ax, (key, _) in zip(axes, x_axes, strict=True):
            xs = run.column(key)
            ax.plot(*_points(xs, rewards), marker="o", markersize=3.5, linewidth=1.6,
                    color=run_colour(i), label=labels[i])
            ex, ey = _points(xs, evals)
            if ex:
                has_eval = True
                ax.plot(ex, ey, marker="D", markersize=6, linestyle="--", linewidth=1,
                        color=run_colour(i), markerfacecolor="white",
                        label=f"{labels[i]}: evaluation (deterministic)")
    targets = {t for t in (r.target for r in runs) if t is not None}
    for ax, (key, xlabel) in zip(axes, x_axes, strict=True):
        ax.set_xlabel(xlabel)
        _style(ax)
        for target in sorted(targets):
            if top > -math.inf and target <= 1.5 * max(top, 1.0):  # else it squashes the curves
                ax.axhline(target, color="black", linestyle=":", linewidth=1,
                           label=f"target {target:g}")
        if key == "total_cost":
            ax.xaxis.set_major_formatter(MoneyFormatter())
        if key == "total_env_steps":
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _p: f"{v:,.0f}"))
        ax.xaxis.set_major_locator(MaxNLocator(5))
    axes[0].set_ylabel("mean episode reward")
    axes[0].set_title("per env steps")
    axes[1].set_title("per wall time")
    axes[2].set_title("per cost")
    handles, names = axes[0].get_legend_handles_labels()  # the same in every panel
    fig.legend(handles, names, loc="outside upper center", ncol=min(len(names), 4),
               fontsize=9, frameon=False)
    caption = ("Mean return of the episodes that ended in each round's rollouts (training "
               "policy, sampling), one point per round")
    if has_eval:
        caption += "; diamonds: the deterministic evaluation run during training"
    return Plot("reward", "Reward", caption + ".", fig)


def actors_plot(runs: Sequence[RunFolder]) -> Plot:
    """How many actors each round used (what the scheduler decided, cut by the budget)."""
    fig = Figure(figsize=(10, 3.6), layout="constrained")
    ax = fig.subplots()
    labels = _labels(runs)
    for i, run in enumerate(runs):
        rounds, actors = _points(run.column("round"), run.column("actors"))
        ax.step(rounds, actors, where="mid", marker="o", markersize=3.5, color=run_colour(i),
                label=labels[i])
    ax.set_xlabel("round")
    ax.set_ylabel("actors")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(bottom=0)
    _style(ax)
    ax.legend(loc="best", fontsize=9)
    return Plot("actors", "Actors per round",
                "Actors sampling in each round: the scheduler's choice, cut to what the budget "
                "left could pay for.", fig)


def phases_plot(runs: Sequence[RunFolder]) -> Plot:
    """Each round's time stacked by phase, a panel per run."""
    fig = Figure(figsize=(10, 1.4 + 2.8 * len(runs)), layout="constrained")
    axes = fig.subplots(len(runs), 1, squeeze=False)[:, 0]
    labels = _labels(runs)
    for ax, run, label in zip(axes, runs, labels, strict=True):
        rounds = [r or 0.0 for r in run.column("round")]
        bottom = [0.0] * len(rounds)
        for phase in PHASES:
            columns = [run.column(k) for k in phase.keys]
            heights = [sum(c[j] or 0.0 for c in columns) for j in range(len(rounds))]
            if not any(heights) and phase.keys == ("eval_time",):
                continue  # no evaluation during training: not in the legend either
            ax.bar(rounds, heights, bottom=bottom, width=0.8, color=phase.colour,
                   label=phase.label)
            bottom = [b + h for b, h in zip(bottom, heights, strict=True)]
        ax.set_title(label, fontsize=10, loc="left")
        ax.set_ylabel("seconds")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        _style(ax)
        if not rounds:
            ax.text(0.5, 0.5, "no rounds yet", transform=ax.transAxes, ha="center")
    axes[-1].set_xlabel("round")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside upper center", ncol=min(len(names), 4),
               fontsize=9, frameon=False)
    return Plot("phases", "Round time by phase",
                "Where each round's wall time went. Actors sample in parallel, so sample and "
                "actor transfer are the slowest actor's; learner start is the wait for the "
                "learner after the actors finished (its cold start when it was not kept warm); "
                "overhead is the rest of the round (the driver's own work). Evaluation, when "
                "the run evaluates during training, is the driver's time after the round.", fig)


def _run_origin(run: RunFolder) -> float:
    """Time zero of the ledger's plots: the run's first launch request."""
    return min((i.requested_at for i in run.instances), default=run.started_at)


def _run_end(run: RunFolder) -> float:
    """The latest instant the run is known to have got to: its last file written, or
    the latest time in its ledger (what a launch never closed is drawn up to)."""
    times = [run.last_written_at]
    for inst in run.instances:
        times += [inst.requested_at, inst.ready_at or 0.0, inst.stopped_at or 0.0,
                  *(end for _, end in inst.busy or [])]
    return max(times)


def accrued_cost(instances: Sequence[InstanceRecord], at: float) -> float:
    """Cost billed by `at`, each closed instance's cost spread evenly over its life."""
    total = 0.0
    for inst in instances:
        if inst.cost is None or inst.stopped_at is None:
            continue
        life = inst.stopped_at - inst.requested_at
        share = 1.0 if life <= 0 else min(1.0, max(0.0, (at - inst.requested_at) / life))
        total += inst.cost * share
    return total


def _cost_series(run: RunFolder) -> list[tuple[str, list[float], list[float]]]:
    """(series, seconds since the first launch, cumulative USD): all instances, each role,
    and the fixed cluster (only from a summary that covers the whole run)."""
    origin = _run_origin(run)
    closed = [inst for inst in run.instances if inst.closed and inst.cost is not None]
    # the curves are piecewise linear between these instants: exact, with few points
    times = sorted({origin, *(inst.requested_at for inst in closed),
                    *(inst.stopped_at or origin for inst in closed)})
    xs = [t - origin for t in times]
    series = [("all", xs, [accrued_cost(closed, t) for t in times])]
    for role in sorted({inst.role for inst in closed}):
        members = [inst for inst in closed if inst.role == role]
        series.append((role, xs, [accrued_cost(members, t) for t in times]))
    summary = run.summary
    if summary and run.state.complete and summary.get("wall_seconds") \
            and summary.get("fixed_cluster_cost"):
        series.append(("fixed cluster", [0.0, float(summary["wall_seconds"])],
                       [0.0, float(summary["fixed_cluster_cost"])]))
    return series


SERIES_STYLES: dict[str, LineStyleType] = {"all": "-", "actor": "--", "learner": "-.",
                                           "fixed cluster": ":"}
SERIES_COLOURS = {"all": "black", "fixed cluster": "tab:gray", **ROLE_COLOURS}


def _series_label(name: str, run: RunFolder) -> str:
    if name == "all":
        return "all instances"
    if name == "fixed cluster":
        max_actors = (run.summary or {}).get("max_actors") or run.run.get("max_actors", "?")
        return f"fixed cluster ({max_actors} actors + a learner, billed busy or idle)"
    return f"{name} instances"


def cost_plot(runs: Sequence[RunFolder]) -> Plot:
    """Cumulative cost by role, and the fixed cluster's bill for the same wall time.

    One run: a colour per series. Several: a colour per run and a line style per
    series, with a legend of each (not one entry per run and series)."""
    fig = Figure(figsize=(10, 4.4), layout="constrained")
    ax = fig.subplots()
    labels, one_run = _labels(runs), len(runs) == 1
    drawn: dict[str, str] = {}  # series name -> its label, in drawing order
    for i, run in enumerate(runs):
        for name, xs, ys in _cost_series(run):
            drawn.setdefault(name, _series_label(name, run))
            ax.plot(xs, ys, linestyle=SERIES_STYLES.get(name, "--"),
                    linewidth=2 if name in ("all", "fixed cluster") else 1.4,
                    color=SERIES_COLOURS.get(name, OTHER_ROLE_COLOUR) if one_run
                    else run_colour(i), label=drawn[name])
    ax.set_xlabel("seconds since the run's first launch")
    ax.set_ylabel("cumulative cost (USD)")
    ax.yaxis.set_major_formatter(MoneyFormatter())
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    _style(ax)
    if one_run:
        ax.legend(loc="upper left", fontsize=9)
    else:
        handles = [Line2D([], [], color=run_colour(i), linewidth=2, label=label)
                   for i, label in enumerate(labels)]
        handles += [Line2D([], [], color="black", linestyle=SERIES_STYLES.get(name, "--"),
                           label=label.split(" (")[0]) for name, label in drawn.items()]
        fig.legend(handles=handles, loc="outside right upper", fontsize=9, frameon=False)
    caption = ("What the run's instances were billed (ledger.jsonl), each instance's billed "
               "cost spread evenly over its life, by role; beside it what a fixed cluster of "
               "I_max actor machines and a learner machine would have billed for the run's "
               "wall time (summary.json).")
    unclosed = sum(not inst.closed for run in runs for inst in run.instances)
    if unclosed:
        caption += (f" {unclosed} launched instance(s) were never closed (a killed driver) "
                    "and are not in the curves: `minions deploy --resume` bills them.")
    if any(not r.state.complete for r in runs):
        caption += " A run without an up-to-date summary.json has no fixed-cluster line."
    return Plot("cost", "Cumulative cost", caption, fig)


def _timeline_bars(ax: Axes, row: int, inst: InstanceRecord, origin: float,
                   run_end: float) -> None:
    """One instance's row: starting, then warm idle under its calls (or one 'up' bar)."""
    height, y = 0.8, row - 0.4
    busy_colour = ROLE_COLOURS.get(inst.role, OTHER_ROLE_COLOUR)
    idle_colour = IDLE_COLOURS.get(inst.role, "#d9c3b8")
    end = inst.stopped_at if inst.stopped_at is not None else run_end
    ready = inst.ready_at if inst.ready_at is not None else end
    if not inst.closed:
        ax.broken_barh([(inst.requested_at - origin, end - inst.requested_at)], (y, height),
                       facecolor="white", edgecolor=busy_colour, hatch="///", linewidth=0.8)
        return
    ax.broken_barh([(inst.requested_at - origin, max(0.0, ready - inst.requested_at))],
                   (y, height), facecolor=STARTING_COLOUR)
    if inst.busy is None:
        ax.broken_barh([(ready - origin, max(0.0, end - ready))], (y, height),
                       facecolor=UP_COLOUR)
        return
    ax.broken_barh([(ready - origin, max(0.0, end - ready))], (y, height), facecolor=idle_colour)
    ax.broken_barh([(start - origin, stop - start) for start, stop in inst.busy], (y, height),
                   facecolor=busy_colour)


def timeline_plot(runs: Sequence[RunFolder]) -> Plot:
    """Every instance's life: starting, busy in each call, warm idle, a panel per run."""
    heights = [1.2 + 0.28 * min(max(len(r.instances), 2), 40) for r in runs]
    fig = Figure(figsize=(12, 0.9 + sum(heights)), layout="constrained")
    axes = fig.subplots(len(runs), 1, squeeze=False, height_ratios=heights)[:, 0]
    labels = _labels(runs)
    roles: set[str] = set()
    legacy = unclosed = False
    for ax, run, label in zip(axes, runs, labels, strict=True):
        origin, run_end = _run_origin(run), _run_end(run)
        for row, inst in enumerate(run.instances):
            _timeline_bars(ax, row, inst, origin, run_end)
            roles.add(inst.role)
            legacy |= inst.closed and inst.busy is None
            unclosed |= not inst.closed
        ax.set_title(label, fontsize=10, loc="left")
        ax.set_ylim(len(run.instances) - 0.5, -0.5)  # first launch on top
        if len(run.instances) <= 40:
            ax.set_yticks(range(len(run.instances)),
                          [i.instance_id for i in run.instances], fontsize=8)
        else:
            ax.set_ylabel(f"{len(run.instances)} instances, in launch order")
        ax.set_xlim(left=0)
        ax.grid(True, axis="x", alpha=0.3)
        ax.spines[["top", "right"]].set_visible(False)
        if not run.instances:
            ax.text(0.5, 0.5, "no instances in the ledger", transform=ax.transAxes,
                    ha="center")
    axes[-1].set_xlabel("seconds since the run's first launch")
    handles: list[Patch | Line2D] = [Patch(facecolor=STARTING_COLOUR,
                                           label="starting (requested → ready)")]
    for role in sorted(roles):
        handles.append(Patch(facecolor=ROLE_COLOURS.get(role, OTHER_ROLE_COLOUR),
                             label=f"{role}: busy in a call"))
        handles.append(Patch(facecolor=IDLE_COLOURS.get(role, "#d9c3b8"),
                             label=f"{role}: warm idle (billed)"))
    if legacy:
        handles.append(Patch(facecolor=UP_COLOUR, label="up (calls not recorded)"))
    if unclosed:
        handles.append(Patch(facecolor="white", edgecolor="black", hatch="///",
                             label="never closed (driver killed)"))
    fig.legend(handles=handles, loc="outside upper center", ncol=min(len(handles), 4),
               fontsize=9, frameon=False)
    caption = ("Each instance from its launch request to its stop: starting (cold start), "
               "busy (each call), and warm idle in between, which is billed too.")
    if legacy:
        caption += (" A ledger written before calls were recorded one by one shows an instance "
                    "as starting, then one 'up' bar.")
    if unclosed:
        caption += (" Hatched: launched but never closed in the ledger (the driver was killed); "
                    "drawn to the run's last written file.")
    return Plot("timeline", "Instance timeline", caption, fig)


PLOTS: tuple[tuple[str, Callable[[Sequence[RunFolder]], Plot]], ...] = (
    ("reward", reward_plot), ("actors", actors_plot), ("phases", phases_plot),
    ("cost", cost_plot), ("timeline", timeline_plot))
"""Every plot of the report, in page order, with its name (for progress and PNG files)."""
