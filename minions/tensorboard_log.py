"""TensorBoard scalars of a run, one point per round, under RUN_DIR/tb.

The x axis is the run's total env steps (as SB3 and CleanRL log), so runs
with different round sizes or actor counts compare on the same axis; each
point also carries the round's wall-clock time, for TensorBoard's
"relative" and "wall" views. A resumed run writes into the same folder with
`purge_step` at the checkpoint's env steps + 1: TensorBoard then drops the
points a killed driver wrote after its last checkpoint, and the curves go
on as one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from minions import rundir

if TYPE_CHECKING:
    from minions.trainer import RoundMetrics

TB_FOLDER = "tb"

SCALARS: tuple[tuple[str, str], ...] = (
    ("train/reward_mean", "reward_mean"),
    ("train/episodes", "episodes"),
    ("train/env_steps", "env_steps"),
    ("eval/reward_mean", "eval_reward_mean"),
    ("eval/reward_std", "eval_reward_std"),
    ("train/learning_rate", "learning_rate"),
    ("loss/learner", "learner_loss"),
    ("loss/kl", "kl"),
    ("loss/kl_coef", "kl_coef"),
    ("loss/entropy", "entropy"),
    ("loss/explained_variance", "explained_variance"),
    ("run/actors", "actors"),
    ("run/warm_actors", "warm_actors"),
    ("run/new_actors", "new_actors"),
    ("run/failed_calls", "failed_calls"),
    ("time/round", "round_time"),
    ("time/launch", "launch_time"),
    ("time/sample", "sample_time"),
    ("time/actor_transfer", "actor_transfer_time"),
    ("time/learner_acquire", "learner_acquire_time"),
    ("time/learn", "learn_time"),
    ("time/learner_transfer", "learner_transfer_time"),
    ("time/overhead", "overhead_time"),
    ("time/eval", "eval_time"),
    ("time/elapsed", "elapsed"),
    ("cost/round", "round_cost"),
    ("cost/total", "total_cost"),
    ("cost/budget_left", "budget_left"),
)
"""(TensorBoard tag, RoundMetrics field) of every curve; a None value (no episode
ended, no evaluation that round) is left out rather than drawn as 0."""


@dataclass
class TensorBoardLog:
    """Writes each round's metrics as scalars; a context manager that closes the writer."""

    run_dir: Path
    resume_after_steps: int | None = None
    """The checkpoint's total env steps when the run is resumed (None for a new run)."""

    def __post_init__(self) -> None:
        from torch.utils.tensorboard import SummaryWriter  # imports tensorboard: 0.25 s

        rundir.private_dir(self.run_dir / TB_FOLDER)  # 0700, like the rest of the run folder
        purge = None if self.resume_after_steps is None else self.resume_after_steps + 1
        self.writer = SummaryWriter(str(self.run_dir / TB_FOLDER), purge_step=purge,
                                    flush_secs=10)
        for events in (self.run_dir / TB_FOLDER).iterdir():  # opened 0644 by the writer
            events.chmod(0o600)

    def __enter__(self) -> TensorBoardLog:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def round(self, m: RoundMetrics) -> None:
        now = time.time()
        for tag, name in SCALARS:
            value = getattr(m, name)
            if value is not None:
                self.writer.add_scalar(tag, float(value), m.total_env_steps, walltime=now)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
