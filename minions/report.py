"""What a person sees: the live progress display and the end-of-run summary."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from minions.trainer import RoundMetrics, RunSummary


def _reward(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


class RunDisplay:
    """A progress bar over rounds with reward, actors and cost, and a line per round."""

    def __init__(self, max_rounds: int, target: float | None, enabled: bool = True) -> None:
        self.console = Console(stderr=True)
        self.enabled = enabled
        self.target = target
        self.progress = Progress(
            TextColumn("round {task.completed}/{task.total}"),
            BarColumn(bar_width=20),
            TextColumn("reward {task.fields[reward]} / {task.fields[target]}"),
            TextColumn("actors {task.fields[actors]}"),
            TextColumn("cost ${task.fields[cost]}"),
            TimeElapsedColumn(),
            console=self.console, disable=not enabled, transient=True,
        )
        self.task = self.progress.add_task(
            "train", total=max_rounds, reward="-", actors="-", cost="0.0000",
            target=_reward(target))

    def __enter__(self) -> RunDisplay:
        self.progress.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.progress.stop()

    def update(self, m: RoundMetrics) -> None:
        self.progress.update(self.task, completed=m.round, reward=_reward(m.reward_mean),
                             actors=str(m.actors), cost=f"{m.total_cost:.4f}")
        if self.enabled:
            self.progress.console.print(
                f"round {m.round:3d}  reward {_reward(m.reward_mean):>6}  actors {m.actors:2d}  "
                f"steps {m.total_env_steps:>8d}  {m.round_time:5.2f} s  ${m.total_cost:.5f}  "
                f"{m.elapsed:6.1f} s"
                + ("" if m.eval_reward_mean is None else
                   f"  eval {m.eval_reward_mean:.1f} ± {m.eval_reward_std or 0:.1f}"),
                highlight=False)


def print_summary(summary: RunSummary, console: Console | None = None) -> None:
    console = console or Console()
    table = Table(title=f"run {summary.run_id}", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    outcome = "yes" if summary.target_reached else "no"
    rows = [
        ("stopped by", summary.stop_reason),
        *([("why", summary.stop_detail)] if summary.stop_detail else []),
        ("target reached", f"{outcome} (target {_reward(summary.target)}, "
                           f"final {_reward(summary.final_reward)}, "
                           f"best {_reward(summary.best_reward)})"),
        *([("evaluation", f"final {_reward(summary.final_eval_reward)}, best "
                          f"{_reward(summary.best_eval_reward)} (deterministic, during "
                          f"training; the target is judged on {summary.stop_on})")]
          if summary.final_eval_reward is not None else []),
        ("rounds", str(summary.rounds)),
        ("env steps", f"{summary.env_steps:,}"),
        ("wall time", f"{summary.wall_seconds:.1f} s"),
        ("cost", f"${summary.cost:.5f} of ${summary.budget:.2f} budget"),
        ("priced as", summary.price_sheet),
        ("fixed cluster", f"${summary.fixed_cluster_cost:.5f} for the same wall time on "
                          "I_max actors + a learner, billed busy or idle"),
        ("function time", f"{summary.ledger.get('busy_seconds', 0):.1f} s busy, "
                          f"{summary.ledger.get('idle_seconds', 0):.1f} s idle or starting "
                          f"(billed) over {int(summary.ledger.get('instances', 0))} instances"),
        ("run folder", summary.run_dir),
    ]
    for key, value in rows:
        table.add_row(key, value)
    console.print(table)
