"""A run folder read back into one typed record: config, rounds, instances, summary, state.

A run folder (`runs/<run id>/`, made by `minions deploy`) is recognised by its
config.json, written before anything is launched. Everything else may be
missing or partial: a run killed before its first round has no metrics.jsonl,
a killed driver leaves launches in ledger-open.jsonl that ledger.jsonl never
closed, and only a driver that got to its exit writes summary.json. Reading
never fails on those; it records what is there and says what state the run
was left in.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from minions import driver_mark, jsonl
from minions.errors import RunDirectoryError

CONFIG, METRICS, LEDGER, LEDGER_OPEN, SUMMARY, CHECKPOINT = (
    "config.json", "metrics.jsonl", "ledger.jsonl", "ledger-open.jsonl", "summary.json",
    "checkpoint.pt")

WHAT_A_RUN_FOLDER_HOLDS = (
    "a run folder (runs/<run id>/, made by `minions deploy`) holds config.json, and once it "
    "has run metrics.jsonl, ledger.jsonl, checkpoint.pt and summary.json")

# The trainer's stop reasons (minions.trainer.STOP_*), repeated so reading a run
# folder does not import torch.
STOP_TARGET, STOP_BUDGET, STOP_ROUNDS, STOP_INTERRUPTED = (
    "target reached", "budget", "round limit", "interrupted")


@dataclass(frozen=True)
class RunState:
    """How a run was left: a short label for tables and a sentence for the report."""

    label: str
    detail: str
    resumable: bool
    """It stopped before its end (killed, interrupted, failed): `minions deploy --resume`
    continues it."""
    complete: bool
    """summary.json is there and covers every round in the folder."""


@dataclass(frozen=True)
class InstanceRecord:
    """One instance's life from the ledger: wall-clock seconds, as the ledger holds them."""

    instance_id: str
    role: str
    requested_at: float
    ready_at: float | None
    stopped_at: float | None
    """None: launched (ledger-open.jsonl) but never closed, the driver was killed."""
    calls: int
    busy_seconds: float
    busy: list[tuple[float, float]] | None
    """Each call's (start, end); None in a ledger written before they were recorded."""
    cost: float | None
    """What it was billed; None while it was never closed (a resume bills it)."""

    @property
    def closed(self) -> bool:
        return self.stopped_at is not None


@dataclass
class RunFolder:
    path: Path
    run_id: str
    config: dict[str, Any]
    """config.json as written: `run`, `workload`, `backend`, `scheduler` tables."""
    metrics: list[dict[str, Any]]
    """metrics.jsonl, one dict per round (RoundMetrics' fields; newer runs may add keys)."""
    instances: list[InstanceRecord]
    """Closed instances and launches never closed, in launch order."""
    summary: dict[str, Any] | None
    """summary.json (RunSummary's fields), None when the driver never wrote one."""
    state: RunState
    started_at: float
    """When the run started (config.json's modification time, written first)."""
    last_written_at: float
    """When the driver last wrote the run's files (config, metrics, launches, checkpoint,
    summary; not ledger.jsonl, whose lines hold their own times): what a killed run got
    to."""
    notes: list[str] = field(default_factory=list)
    """What could not be read (a torn or corrupt line), to show in the report."""

    @property
    def run(self) -> dict[str, Any]:
        table = self.config.get("run", {})
        return table if isinstance(table, dict) else {}

    @property
    def env_id(self) -> str:
        workload = self.config.get("workload", {})
        return str(workload.get("env_id", "?")) if isinstance(workload, dict) else "?"

    @property
    def backend(self) -> str:
        return str(self.run.get("backend", "?"))

    @property
    def scheduler(self) -> str:
        return str(self.run.get("scheduler", "?"))

    @property
    def label(self) -> str:
        """What a legend calls the run: its id and scheduler."""
        return f"{self.run_id} ({self.scheduler})"

    def column(self, key: str) -> list[float | None]:
        """One metrics field over the rounds; None where a row lacks it or holds null."""
        values: list[float | None] = []
        for row in self.metrics:
            value = row.get(key)
            values.append(float(value) if isinstance(value, int | float) else None)
        return values

    def _summary_or_last(self, summary_key: str, metrics_key: str) -> float | None:
        """From summary.json when it covers every round, else the last round's line."""
        if self.summary is not None and self.state.complete:
            value = self.summary.get(summary_key)
            return float(value) if isinstance(value, int | float) else None
        if self.metrics:
            value = self.metrics[-1].get(metrics_key)
            return float(value) if isinstance(value, int | float) else None
        return None

    @property
    def rounds(self) -> int:
        if self.metrics:
            return int(self.metrics[-1].get("round", len(self.metrics)))
        return int(self.summary.get("rounds", 0)) if self.summary else 0

    @property
    def env_steps(self) -> int:
        return int(self._summary_or_last("env_steps", "total_env_steps") or 0)

    @property
    def cost(self) -> float:
        """What the run cost: the summary's total; for a killed run, what its closed
        instances were billed or the last round's running total, whichever is more
        (instances it never closed are billed only when it is resumed)."""
        last = self._summary_or_last("cost", "total_cost") or 0.0
        if self.summary is not None and self.state.complete:
            return last
        return max(last, sum(i.cost or 0.0 for i in self.instances))

    @property
    def wall_seconds(self) -> float | None:
        return self._summary_or_last("wall_seconds", "elapsed")

    @property
    def best_reward(self) -> float | None:
        rewards = [r for r in self.column("reward_mean") if r is not None]
        if rewards:
            return max(rewards)
        return self._summary_or_last("best_reward", "reward_mean")

    @property
    def target(self) -> float | None:
        value = self.summary.get("target") if self.summary else self.run.get("target")
        return float(value) if isinstance(value, int | float) else None


def is_run_folder(path: Path) -> bool:
    return path.is_dir() and (path / CONFIG).is_file()


def read_run(path: Path) -> RunFolder:
    """Read the run folder at `path`; RunDirectoryError when it is not one or is unreadable."""
    path = Path(path)
    if not path.exists():
        raise RunDirectoryError(f"{path} does not exist; {WHAT_A_RUN_FOLDER_HOLDS}")
    if not is_run_folder(path):
        what = "is not a folder" if not path.is_dir() else f"has no {CONFIG}"
        raise RunDirectoryError(f"{path} is not a run folder: it {what}; "
                                f"{WHAT_A_RUN_FOLDER_HOLDS}")
    config = _read_json(path / CONFIG)
    summary = _read_json(path / SUMMARY) if (path / SUMMARY).is_file() else None
    notes: list[str] = []
    metrics = _read_lines(path / METRICS, notes)
    instances = _instances(_read_lines(path / LEDGER, notes),
                           _read_lines(path / LEDGER_OPEN, notes), notes)
    mtimes = [(path / name).stat().st_mtime for name in (CONFIG, METRICS, LEDGER_OPEN,
                                                        CHECKPOINT, SUMMARY)
              if (path / name).is_file()]
    run_id = str(config.get("run_id") or (summary or {}).get("run_id") or path.name)
    return RunFolder(
        path=path, run_id=run_id, config=config, metrics=metrics, instances=instances,
        summary=summary, state=run_state(path, summary, metrics), notes=notes,
        started_at=(path / CONFIG).stat().st_mtime, last_written_at=max(mtimes))


def scan_runs(root: Path) -> tuple[list[RunFolder], list[tuple[Path, str]]]:
    """The run folders directly under `root`, oldest first, and those that could not be
    read (with why). Folders that are not run folders (runs/schedulers) are skipped."""
    runs: list[RunFolder] = []
    unreadable: list[tuple[Path, str]] = []
    for child in sorted(root.iterdir()):
        if not is_run_folder(child):
            continue
        try:
            runs.append(read_run(child))
        except RunDirectoryError as exc:
            unreadable.append((child, str(exc)))
    runs.sort(key=lambda r: r.started_at)
    return runs, unreadable


def run_state(path: Path, summary: dict[str, Any] | None,
              metrics: list[dict[str, Any]]) -> RunState:
    """Why the run stopped, or that it was killed (then it can be resumed).

    A killed driver writes no summary.json. A run that was resumed and killed again
    keeps the summary of its earlier end: it is stale when checkpoint.pt was written
    after it, or when metrics.jsonl holds rounds beyond the summary's.
    """
    resume = f"resume with `minions deploy --resume {path}`"
    driver = driver_mark.running(path)
    if driver is not None:
        return RunState("running", f"Running now (driver process {driver}); this report "
                        "shows what the run has got to so far.", False, False)
    if summary is None:
        return RunState(
            "killed, resumable",
            f"No {SUMMARY}: the driver was killed; this report shows what the run got to. "
            f"{resume[0].upper() + resume[1:]}.", True, False)
    last_round = int(metrics[-1].get("round", 0)) if metrics else 0
    checkpoint, summary_file = path / CHECKPOINT, path / SUMMARY
    # a second's margin: coarse timestamps, or a copy that wrote the files out of order
    newer_checkpoint = (checkpoint.is_file()
                        and checkpoint.stat().st_mtime > summary_file.stat().st_mtime + 1.0)
    if last_round > int(summary.get("rounds", 0)) or newer_checkpoint:
        return RunState(
            "killed, resumable",
            f"{SUMMARY} is older than the run's last round: the run was resumed and then "
            f"killed; this report shows what it got to. "
            f"{resume[0].upper() + resume[1:]}.", True, False)
    reason = str(summary.get("stop_reason", "?"))
    if reason == STOP_TARGET:
        return RunState("finished: target reached", "Finished: the target reward was reached.",
                        False, True)
    if reason == STOP_ROUNDS:
        return RunState("finished: round limit", "Finished at the round limit, before the "
                        "target reward.", False, True)
    if reason == STOP_BUDGET:
        return RunState("stopped by budget", "Stopped by the budget: the next round could "
                        "not be paid for in the worst case.", False, True)
    if reason == STOP_INTERRUPTED:
        return RunState("interrupted, resumable", f"Interrupted (Ctrl-C or SIGTERM); "
                        f"{resume}.", True, True)
    if reason.startswith("error"):
        return RunState(f"failed, resumable ({reason})", f"Stopped by an {reason}; {resume} "
                        "once it is fixed.", True, True)
    return RunState(reason, f"Stopped: {reason}.", False, True)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise RunDirectoryError(f"cannot read {path}: {os.strerror(exc.errno or 0)}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunDirectoryError(f"{path} is not valid JSON ({exc}); "
                                f"{WHAT_A_RUN_FOLDER_HOLDS}") from exc
    if not isinstance(data, dict):
        raise RunDirectoryError(f"{path} holds no JSON object; {WHAT_A_RUN_FOLDER_HOLDS}")
    return data


def _read_lines(path: Path, notes: list[str]) -> list[dict[str, Any]]:
    """A JSON Lines file's records, [] when it is missing; a corrupt file is noted, not
    fatal (the report still shows the rest of the run)."""
    if not path.is_file():
        return []
    try:
        records = jsonl.read(path)
    except OSError as exc:
        raise RunDirectoryError(f"cannot read {path}: {os.strerror(exc.errno or 0)}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        notes.append(f"{path.name} could not be read ({exc}); it is left out")
        return []
    return [r for r in records if isinstance(r, dict)]


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def _instances(closed: list[dict[str, Any]], launched: list[dict[str, Any]],
               notes: list[str]) -> list[InstanceRecord]:
    """Closed lives from ledger.jsonl, and the launches it never closed."""
    records: dict[str, InstanceRecord] = {}
    for file, lines in ((LEDGER, closed), (LEDGER_OPEN, launched)):
        for r in lines:
            try:
                record = _instance(r, closed=file == LEDGER)
            except (KeyError, TypeError, ValueError) as exc:
                notes.append(f"a line of {file} could not be read ({exc!r}); it is left out")
                continue
            records.setdefault(record.instance_id, record)
    return sorted(records.values(), key=lambda i: i.requested_at)


def _instance(r: dict[str, Any], closed: bool) -> InstanceRecord:
    """A ledger.jsonl line (closed) or a ledger-open.jsonl line (a launch)."""
    busy = r.get("busy") if closed else None
    return InstanceRecord(
        instance_id=str(r["instance_id"]), role=str(r.get("role", "?")),
        requested_at=float(r["requested_at"]),
        ready_at=_number(r.get("ready_at")) if closed else None,
        stopped_at=_number(r.get("stopped_at")) if closed else None,
        calls=int(r.get("calls", 0)) if closed else 0,
        busy_seconds=float(r.get("busy_seconds") or 0.0) if closed else 0.0,
        busy=None if busy is None else [(float(a), float(b)) for a, b in busy],
        cost=_number(r.get("cost")) if closed else None)
