"""Helpers shared by the bench scripts: statistics, tables, machine facts, JSON output.

Not a benchmark itself; the scripts import it from their own folder
(`python bench/<script>.py` puts bench/ on sys.path).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent


def minions_command() -> list[str]:
    """The `minions` command of this venv (or the module, where no script is installed)."""
    exe = VENV_BIN / "minions"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "minions.cli"]


def median(values: Sequence[float]) -> float:
    return statistics.median(values) if values else math.nan


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value, NaN for none)."""
    if not values:
        return math.nan, math.nan
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100), linear between closest ranks."""
    if not values:
        return math.nan
    ordered = sorted(values)
    if len(ordered) == 1:
        return ordered[0]
    rank = (len(ordered) - 1) * q / 100.0
    lo, hi = math.floor(rank), math.ceil(rank)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (rank - lo)


def summarize(values: Sequence[float]) -> dict[str, float]:
    """median, p90, min, max and count of a list of timings."""
    return {
        "median": median(values), "p90": percentile(values, 90),
        "min": min(values) if values else math.nan, "max": max(values) if values else math.nan,
        "n": len(values),
    }


def fmt_seconds(seconds: float | None) -> str:
    """A duration with a unit that keeps three significant digits readable."""
    if seconds is None or not math.isfinite(seconds):
        return "-"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:,.{digits}f}"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value)


def table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain-text table: first column left-aligned, the others right-aligned."""
    cells = [[str(c) for c in header]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]

    def line(row: Sequence[str]) -> str:
        parts = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:],
                                                                          strict=True)]
        return "  ".join(parts).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    out = [title, rule, line(cells[0]), rule, *(line(r) for r in cells[1:]), rule]
    return "\n".join(out)


def machine() -> dict[str, Any]:
    """Facts that make a result comparable (and say how busy the machine was)."""
    info: dict[str, Any] = {
        "python": platform.python_version(), "platform": platform.platform(),
        "cpus": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    with contextlib.suppress(OSError):
        info["loadavg_1_5_15"] = list(os.getloadavg())
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    return info


def write_json(path: str | None, result: dict[str, Any]) -> None:
    if not path:
        return
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_clean(result), indent=2, default=_default) + "\n")
    print(f"\nwrote {out}")


def _clean(value: Any) -> Any:
    """NaN and infinity become null (json.dumps would write invalid JSON for them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _default(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def parse_pairs(pairs: list[str]) -> dict[str, str]:
    """--workload KEY=VALUE flags as a dict (dashes in keys become underscores)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--workload takes KEY=VALUE, got {pair!r}")
        out[key.strip().replace("-", "_")] = value.strip()
    return out


def busy_note() -> str:
    try:
        load1 = os.getloadavg()[0]
    except OSError:
        return ""
    cpus = os.cpu_count() or 1
    if load1 > 0.5 * cpus:
        return (f"note: 1-minute load average {load1:.2f} on {cpus} CPUs at the start: "
                "the machine is busy, numbers are not representative")
    return ""


def wait_for_quiet(below: float, limit_s: float) -> float:
    """Wait (up to `limit_s`) until the 1-minute load average is under `below`; return
    the load it ended at. A run's own load decays with a one-minute time constant, so
    back-to-back runs otherwise start each other's clocks on a busy machine."""
    deadline = time.monotonic() + limit_s
    load = os.getloadavg()[0]
    while load >= below and time.monotonic() < deadline:
        time.sleep(2.0)
        load = os.getloadavg()[0]
    return load
