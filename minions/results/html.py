"""The report page: one self-contained HTML file, plots inline as base64 PNGs.

Nothing on the page is fetched: no scripts, no stylesheets, no fonts, no
images other than `data:` URLs, so the file can be mailed, archived or
opened offline and shows the same. Runs are the columns of its tables, so
several runs (schedulers) read side by side.
"""

from __future__ import annotations

import base64
import html
import math
import re
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from matplotlib.colors import to_hex

from minions import __version__
from minions.results.plots import Plot, run_colour
from minions.results.runfolder import RunFolder

SECRET_KEY = re.compile(r"password|secret|token|credential|private|api_?key|access_?key", re.I)
"""Config keys whose values the page never shows (e.g. a registry password put in the
TOML file instead of its environment variable): a report is made to be shared."""

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0;
       background: #f6f7f9; color: #1d2125; }
main { max-width: 1560px; margin: 0 auto; padding: 16px 28px 48px; }
h1 { font-size: 1.6rem; margin: 12px 0 4px; }
h2 { font-size: 1.25rem; margin: 32px 0 8px; border-bottom: 1px solid #d0d4da;
     padding-bottom: 4px; }
p.meta { color: #5b636b; margin: 0 0 12px; font-size: 0.9rem; }
.note { background: #fff4d6; border-left: 4px solid #e0a800; padding: 8px 12px;
        margin: 8px 0; }
.note.ok { background: #e8f5e9; border-left-color: #43a047; }
figure { margin: 0 0 8px; background: white; border: 1px solid #d0d4da; padding: 8px; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { color: #3c434a; font-size: 0.9rem; margin-top: 6px; }
table { border-collapse: collapse; background: white; font-size: 0.9rem; }
th, td { border: 1px solid #d0d4da; padding: 4px 10px; text-align: left; vertical-align: top; }
th { background: #eef0f3; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.differs td { background: #fff8e1; }
.swatch { display: inline-block; width: 12px; height: 12px; margin-right: 6px;
          vertical-align: -1px; border-radius: 2px; }
code { font-size: 0.85rem; }
"""


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _number(value: Any, fmt: str, unit: str = "") -> str:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return "–"
    return f"{value:{fmt}}{unit}"


def seconds(value: float | None) -> str:
    """3.9 s, 2 min 05 s, 1 h 02 min."""
    if value is None:
        return "–"
    if value < 120:
        return f"{value:.1f} s"
    minutes, secs = divmod(round(value), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def money(value: float | None) -> str:
    """$1.25, $0.00295, $0.000702: three significant digits below a dollar."""
    if value is None:
        return "–"
    if value >= 1 or value <= 0:
        return f"${value:,.2f}"
    return f"${value:.{2 - math.floor(math.log10(value))}f}"


def local_time(epoch: float, seconds: bool = True) -> str:
    return time.strftime("%Y-%m-%d %H:%M" + (":%S" if seconds else ""), time.localtime(epoch))


def summary_rows(run: RunFolder) -> list[tuple[str, str]]:
    """The summary table's rows for one run: summary.json's figures when it is complete,
    else what metrics.jsonl and the ledger got to (the state row says which)."""
    s = run.summary if run.state.complete else None
    ledger: Mapping[str, Any] = (s or {}).get("ledger", {}) or {}
    closed = [i for i in run.instances if i.closed]
    fixed = (s or {}).get("fixed_cluster_cost")
    saving = (f" (the run cost {run.cost / fixed:.0%} of it)"
              if isinstance(fixed, int | float) and fixed > 0 else "")
    busy = ledger.get("busy_seconds", sum(i.busy_seconds for i in closed))
    idle = ledger.get("idle_seconds")
    if idle is None:
        idle = sum(max(0.0, (i.stopped_at or 0.0) - i.requested_at - i.busy_seconds)
                   for i in closed)
    instances = int(ledger.get("instances", len(run.instances)))
    return [
        ("state", run.state.label),
        ("env", run.env_id),
        ("backend", run.backend),
        ("scheduler", run.scheduler),
        ("started at", local_time(run.started_at)),
        ("stop reason", str(s.get("stop_reason", "–")) if s else "– (no up-to-date summary)"),
        ("target", _number(run.target, "g")),
        ("best reward", _number(run.best_reward, ".1f")),
        ("final reward", _number((s or {}).get("final_reward", _last(run, "reward_mean")),
                                 ".1f")),
        *_eval_rows(run, s),
        ("rounds", str(run.rounds)),
        ("env steps", f"{run.env_steps:,}"),
        ("wall time", seconds(run.wall_seconds)),
        ("cost", money(run.cost)),
        ("budget", money((s or {}).get("budget", run.run.get("budget")))),
        ("fixed cluster", money(fixed) + saving if isinstance(fixed, int | float) else "–"),
        ("priced as", str((s or {}).get("price_sheet", "–"))),
        ("instances", str(instances)),
        ("function time", f"{busy:.1f} s busy, {idle:.1f} s idle or starting"),
        ("max actors (I_max)", str((s or {}).get("max_actors")
                                   or run.run.get("max_actors", "–"))),
        ("interruptions survived", str((s or {}).get("interruptions", "–"))),
        ("run folder", str(run.path)),
    ]


def _eval_rows(run: RunFolder, s: Mapping[str, Any] | None) -> list[tuple[str, str]]:
    """Rows of the evaluations during training, only for a run that had some."""
    evals = [v for v in run.column("eval_reward_mean") if v is not None]
    if not evals:
        return []
    return [("best eval reward", _number(max(evals), ".1f")),
            ("final eval reward", _number(evals[-1], ".1f")),
            ("target judged on", str((s or {}).get("stop_on") or run.run.get("stop_on", "–")))]


def _last(run: RunFolder, key: str) -> float | None:
    values = [v for v in run.column(key) if v is not None]
    return values[-1] if values else None


def flat_config(config: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, str]]:
    """config.json as `table.key` rows, secrets masked."""
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            yield from flat_config(value, name + ".")
        elif SECRET_KEY.search(str(key)) and value:
            yield name, "(hidden)"
        elif isinstance(value, list | tuple):
            yield name, ", ".join(str(v) for v in value)
        else:
            yield name, "{}" if isinstance(value, Mapping) else str(value)


def _table(head: Sequence[str], rows: Sequence[tuple[str, Sequence[str]]],
           mark_differences: bool) -> str:
    out = ["<table><thead><tr><th></th>"]
    out += [f"<th>{h}</th>" for h in head]
    out.append("</tr></thead><tbody>")
    for key, values in rows:
        differs = mark_differences and len(set(values)) > 1
        out.append(('<tr class="differs">' if differs else "<tr>") + f"<th>{_e(key)}</th>")
        out += [f"<td>{_e(v)}</td>" for v in values]
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _run_heads(runs: Sequence[RunFolder]) -> list[str]:
    return [f'<span class="swatch" style="background:{to_hex(run_colour(i))}"></span>{_e(r.label)}'
            for i, r in enumerate(runs)]


def _keyed_columns(per_run: Sequence[Sequence[tuple[str, str]]]
                   ) -> list[tuple[str, list[str]]]:
    """Rows of `key: value` pairs merged into one row per key, a column per run."""
    keys: list[str] = []
    for pairs in per_run:
        keys += [k for k, _ in pairs if k not in keys]
    maps = [dict(pairs) for pairs in per_run]
    return [(k, [m.get(k, "–") for m in maps]) for k in keys]


def _figure(plot: Plot, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<section id="{_e(plot.name)}"><h2>{_e(plot.title)}</h2><figure>'
            f'<img class="plot" src="data:image/png;base64,{data}" alt="{_e(plot.title)}">'
            f"<figcaption>{_e(plot.caption)}</figcaption></figure></section>")


def render(runs: Sequence[RunFolder], plots: Sequence[tuple[Plot, bytes]]) -> str:
    """The whole page, from the runs and their plots already rendered to PNG."""
    title = ("minions report: " + ", ".join(r.run_id for r in runs))
    notes = []
    for r in runs:
        kind = "note ok" if r.state.complete and not r.state.resumable else "note"
        notes.append(f'<div class="{kind}"><b>{_e(r.label)}</b>: {_e(r.state.detail)}</div>')
        notes += [f'<div class="note"><b>{_e(r.label)}</b>: {_e(n)}</div>' for n in r.notes]
    summary = _keyed_columns([summary_rows(r) for r in runs])
    config = _keyed_columns([list(flat_config(r.config)) for r in runs])
    differs = " Rows that differ between the runs are shaded." if len(runs) > 1 else ""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{STYLE}</style></head><body><main>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="meta">Made {_e(local_time(time.time()))} by minions {_e(__version__)} '
        f"(<code>minions report</code>) from "
        + ", ".join(f"<code>{_e(r.path)}</code>" for r in runs) + ".</p>",
        *notes,
        '<section id="summary"><h2>Summary</h2>',
        _table(_run_heads(runs), summary, mark_differences=False),
        "</section>",
        *[_figure(plot, png) for plot, png in plots],
        '<section id="config"><h2>Config</h2>',
        f'<p class="meta">config.json of each run (secrets hidden).{differs}</p>',
        _table(_run_heads(runs), config, mark_differences=len(runs) > 1),
        "</section></main></body></html>",
    ]
    return "\n".join(parts) + "\n"
