"""`minions report` (one HTML page of a run, or several overlaid) and `minions runs`."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import click
from rich import box
from rich.console import Console, JustifyMethod
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from minions import rundir
from minions.cli_errors import fail
from minions.errors import MinionsError
from minions.results.runfolder import RunFolder, read_run, scan_runs


def _write(path: Path, data: str | bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        rundir.write_private(path, data)  # 0600, as every file of a run folder
    except OSError as exc:
        raise MinionsError(f"cannot write {path}: {exc.strerror}; pass --out (or --png) with "
                           "a folder you can write") from exc


@click.command()
@click.argument("run_dirs", nargs=-1, required=True, metavar="RUN_DIR...",
                type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              metavar="FILE.html", help="the HTML file to write [default: "
              "RUN_DIR/report.html for one run; required for several]")
@click.option("--png", "png_dir", type=click.Path(path_type=Path, file_okay=False),
              default=None, metavar="DIR", help="also write each plot as DIR/NAME.png "
              "(reward, actors, phases, cost, timeline)")
def report(run_dirs: tuple[Path, ...], out: Path | None, png_dir: Path | None) -> None:
    """Write one self-contained HTML page of a run: reward, actors, round phases, cost,
    instance timeline, summary and config.

    Several RUN_DIRs overlay on the same plots (e.g. to compare schedulers). A run that
    was killed, or is still going, reports what it got to.
    """
    from minions.results.html import render
    from minions.results.plots import PLOTS

    try:
        if out is None and len(run_dirs) > 1:
            raise MinionsError(f"{len(run_dirs)} runs go on one page: say where with "
                               "--out FILE.html")
        console = Console(stderr=True)
        progress = Progress(TextColumn("{task.description:<22}"), BarColumn(bar_width=24),
                            TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                            console=console, transient=True,
                            disable=not console.is_terminal)  # a log file gets no bars
        with progress:
            reading = progress.add_task("reading run folders", total=len(run_dirs))
            folders: list[RunFolder] = []
            for run_dir in run_dirs:
                folders.append(read_run(run_dir))
                progress.advance(reading)
            plotting = progress.add_task("plotting", total=len(PLOTS) + 1)
            rendered = []
            for name, make in PLOTS:
                progress.update(plotting, description=f"plotting {name}")
                plot = make(folders)
                rendered.append((plot, plot.png()))
                progress.advance(plotting)
            progress.update(plotting, description="writing the page")
            page = out or folders[0].path / "report.html"
            _write(page, render(folders, rendered))
            written = [page]
            if png_dir is not None:
                for plot, png in rendered:
                    _write(png_dir / f"{plot.name}.png", png)
                    written.append(png_dir / f"{plot.name}.png")
            progress.advance(plotting)
    except MinionsError as exc:
        fail(exc)
    for r in folders:
        if not r.state.complete:
            click.secho(f"note: {r.run_id}: {r.state.detail}", fg="yellow", err=True)
    click.echo(f"report: {page}")
    if png_dir is not None:
        click.echo(f"plots: {', '.join(str(p) for p in written[1:])}")


def _default_root() -> str:
    from minions.config import RunConfig

    return str(next(f.default for f in dataclasses.fields(RunConfig) if f.name == "runs_root"))


@click.command()
@click.option("--root", type=click.Path(path_type=Path, file_okay=False), default=None,
              metavar="DIR", help="the folder that holds one folder per run [default: runs]")
def runs(root: Path | None) -> None:
    """List the runs under the runs folder: what each trained, how it ended, what it cost."""
    from minions.results.html import local_time, money, seconds

    root = root if root is not None else Path(_default_root())
    console = Console()
    if not console.is_terminal and "COLUMNS" not in os.environ:
        console = Console(width=200)  # a pipe or a file: whole lines, not 80 columns
    if not root.is_dir():
        click.echo(f"no runs: {root} does not exist (runs are made by `minions deploy`, "
                   "under --runs-root)")
        return
    try:
        found, unreadable = scan_runs(root)
    except OSError as exc:
        fail(MinionsError(f"cannot list {root}: {exc.strerror}"))
    if not found and not unreadable:
        click.echo(f"no runs in {root}")
        return
    table = Table(title=f"runs in {escape(str(root))}", box=box.SIMPLE_HEAD, pad_edge=False,
                  padding=(0, 1), collapse_padding=True)
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("id", "left"), ("env", "left"), ("backend", "left"), ("scheduler", "left"),
        ("state", "left"), ("rounds", "right"), ("best reward", "right"), ("cost", "right"),
        ("wall time", "right"), ("started at", "left"))
    for name, justify in columns:
        table.add_column(name, justify=justify, overflow="fold")  # 80 columns show all
    for r in found:
        best = r.best_reward
        state = escape(r.state.label)
        table.add_row(escape(r.run_id), escape(r.env_id), escape(r.backend),
                      escape(r.scheduler), f"[yellow]{state}[/]" if r.state.resumable else state,
                      str(r.rounds), "–" if best is None else f"{best:.1f}", money(r.cost),
                      seconds(r.wall_seconds), local_time(r.started_at, seconds=False))
    for path, why in unreadable:
        table.add_row(escape(path.name), "", "", "", f"[red]unreadable: {escape(why)}[/]",
                      "", "", "", "", "")
    console.print(table, highlight=False)
    for r in found:
        if r.state.resumable:
            console.print(f"run {escape(r.run_id)} ({escape(r.state.label)}): resume with "
                          f"`minions deploy --resume {escape(str(r.path))}`",
                          highlight=False, soft_wrap=True)
