"""The `minions` command: deploy a run, list plugins, check a backend, collect leftovers."""

from __future__ import annotations

import dataclasses
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from minions import plugins
from minions.backend import Backend, BackendContext
from minions.config import RunConfig, WorkloadConfig, fields_of, load_config
from minions.errors import MinionsError
from minions.scheduling.cli import scheduler

F = Callable[..., Any]


def _flag(f: dataclasses.Field[Any]) -> str:
    return str(f.metadata.get("flag") or f.name).replace("_", "-")


def _options_from(cls: type) -> Callable[[F], F]:
    """A click option per config field; help and default come from the dataclass."""
    def decorate(func: F) -> F:
        for f in reversed(fields_of(cls)):
            default = f.default if f.default is not dataclasses.MISSING else None
            help_text = f"{f.metadata['help']} [default: {_show(default)}]"
            dest = f"{cls.__name__}__{f.name}"
            if f.type in ("bool", bool):
                func = click.option(f"--{_flag(f)}/--no-{_flag(f)}", dest, default=None,
                                    help=help_text)(func)
            else:
                func = click.option(f"--{_flag(f)}", dest, default=None, metavar="VALUE",
                                    help=help_text)(func)
        return func
    return decorate


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def _split(kwargs: dict[str, Any], cls: type) -> dict[str, Any]:
    prefix = f"{cls.__name__}__"
    return {k[len(prefix):]: v for k, v in kwargs.items() if k.startswith(prefix) and v is not None}


def _fail(exc: MinionsError) -> None:
    click.secho(f"error: {exc}", fg="red", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("-v", "--verbose", is_flag=True, help="log what the driver does")
def main(verbose: bool) -> None:
    """minions: on-policy PPO with actor and learner functions on serverless containers."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _sigterm_as_interrupt() -> None:
    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, handler)


@main.command()
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="TOML file with [run], [workload] and [backend.NAME] tables")
@click.option("--resume", "resume_dir", type=click.Path(path_type=Path), default=None,
              metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint "
              "(its config.json is used; [run] flags given here override it)")
@_options_from(RunConfig)
@_options_from(WorkloadConfig)
def deploy(config_file: Path | None, resume_dir: Path | None, **kwargs: Any) -> None:
    """Train a policy: actors sample, a learner updates, round after round.

    Exit code 0 only when the target reward is reached.
    """
    trainer = None
    try:
        from minions.report import RunDisplay, print_summary
        from minions.trainer import Trainer

        run_flags, workload_flags = _split(kwargs, RunConfig), _split(kwargs, WorkloadConfig)
        if resume_dir is not None:
            if config_file is not None or workload_flags:
                raise MinionsError("--resume continues a run with its own config.json; drop "
                                   "--config and the workload flags")
            trainer = Trainer.resume(resume_dir, run_flags)
            config = trainer.config
        else:
            config = load_config(config_file, run_flags, workload_flags)
            trainer = Trainer(config)
        _sigterm_as_interrupt()
        display = RunDisplay(config.run.max_rounds, trainer.target, enabled=config.run.progress)
        trainer.on_round = display.update
        click.echo(f"{'resuming ' if trainer.resuming else ''}run {trainer.run_id}: "
                   f"{config.workload.env_id} on backend "
                   f"{config.run.backend}, {config.run.actors} actors, target "
                   f"{trainer.target}, budget ${config.run.budget:.2f}", err=True)
        with display:
            summary = trainer.run()
    except KeyboardInterrupt:
        _interrupted(trainer)
    except MinionsError as exc:
        _fail(exc)
    print_summary(summary)
    sys.exit(0 if summary.target_reached else 1)


def _interrupted(trainer: Any) -> None:
    """Say what a Ctrl-C (or SIGTERM) stopped, print what the run got to, exit 130."""
    if trainer is None or not (trainer.run_dir / "config.json").exists():
        click.secho("interrupted before the run started: nothing was launched", fg="yellow",
                    err=True)
    else:
        click.secho("interrupted: every instance of the run was terminated; continue with "
                    f"`minions deploy --resume {trainer.run_dir}`", fg="yellow", err=True)
    if trainer is not None and trainer.summary is not None:
        from minions.report import print_summary

        print_summary(trainer.summary)
    sys.exit(130)


@main.command()
def backends() -> None:
    """List the installed backend and scheduler plugins."""
    for group, title in ((plugins.BACKENDS, "backends"), (plugins.SCHEDULERS, "schedulers")):
        click.echo(f"{title}:")
        found = plugins.installed(group)
        for info in found:
            click.echo(f"  {info.name:10s} {info.target:45s} ({info.distribution} {info.version})")
        if not found:
            click.echo("  (none installed)")


@main.command()
@click.option("--backend", default="local", show_default=True, help="backend to check")
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="TOML file whose [backend.NAME] table configures the backend")
def doctor(backend: str, config_file: Path | None) -> None:
    """Check that a run can start on a backend: credentials, resources, quotas, image.

    Exit code 0 only when every check passes; each failure says what to fix.
    """
    try:
        config = load_config(config_file, {"backend": backend}, {})
        cls = plugins.load(plugins.BACKENDS, backend, Backend)
        be = cls(BackendContext(runs_root=Path(config.run.runs_root),
                                options=config.backend_options))
        try:
            checks = be.doctor()
        finally:
            be.close()
    except MinionsError as exc:
        _fail(exc)
    for check in checks:
        mark = click.style("ok  ", fg="green") if check.ok else click.style("FAIL", fg="red")
        click.echo(f"{mark} {check.name}: {check.detail}")
        if not check.ok and check.fix:
            click.echo(f"     fix: {check.fix}")
    failed = sum(not c.ok for c in checks)
    click.echo(f"{len(checks) - failed} of {len(checks)} checks passed")
    sys.exit(1 if failed else 0)


@main.command()
@click.option("--backend", default="local", show_default=True, help="backend to sweep")
@click.option("--config", "config_file", type=click.Path(path_type=Path), default=None,
              help="TOML file whose [backend.NAME] table configures the backend")
@click.option("--run", "run_id", default=None, help="only this run's instances")
@click.option("--all", "all_runs", is_flag=True, help="every run's instances")
@click.option("--runs-root", default=None, help="folder of run folders [default: the config's, "
                                                "or runs]")
@click.option("--dry-run", is_flag=True, help="list what would be removed")
def gc(backend: str, config_file: Path | None, run_id: str | None, all_runs: bool,
       runs_root: str | None, dry_run: bool) -> None:
    """Find and remove leftover instances (after a crash, or any time)."""
    from minions.trainer import open_backend

    if not run_id and not all_runs:
        _fail(MinionsError("say which instances: --run RUN_ID, or --all for every run"))
    try:
        config = load_config(config_file, {"backend": backend}, {})
        root = Path(runs_root or config.run.runs_root)
        be = open_backend(backend, BackendContext(runs_root=root,
                                                  options=config.backend_options))
        leftovers = be.list_instances(run_id)
        for inst in leftovers:
            click.echo(f"{'would remove' if dry_run else 'removing'} {inst.instance_id} "
                       f"(run {inst.run_id}, {inst.role}, {inst.state})")
        if not dry_run and leftovers:
            be.terminate(leftovers)
        be.close()
        click.echo(f"{len(leftovers)} leftover instance(s) {'found' if dry_run else 'removed'}")
    except MinionsError as exc:
        _fail(exc)


main.add_command(scheduler)


if __name__ == "__main__":
    main()
