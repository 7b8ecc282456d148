"""`minions eval` and `minions export`: use a run's trained policy."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import click

from minions.cli_errors import fail
from minions.errors import MinionsError

if TYPE_CHECKING:
    from minions.export import Step
    from minions.inference import Policy

EVAL_FILE = "eval.json"
EXPORT_FORMATS = ("torchscript", "onnx")
"""minions.export.FORMATS (not imported here: it loads torch, which --help need not)."""
EXTENSIONS = {"torchscript": ".pt", "onnx": ".onnx"}


@contextmanager
def _steps(enabled: bool = True) -> Iterator[Step]:
    """A spinner on stderr naming the long step under way (gone when done; none when
    stderr is not a terminal)."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                   console=console, transient=True,
                   disable=not enabled or not console.is_terminal)
    task = bar.add_task("starting", total=None)
    with bar:
        yield lambda name: bar.update(task, description=name)


def _load(run_dir: Path, step: Step) -> Policy:
    from minions.inference import load_policy

    step(f"loading the policy of {run_dir}")
    return load_policy(run_dir)


@click.command("eval")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--episodes", default=10, show_default=True, type=click.IntRange(min=1),
              help="whole episodes to play (episode i is seeded SEED + i)")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0),
              help="seed of the first episode (and of the actions when --stochastic)")
@click.option("--stochastic", is_flag=True,
              help="sample actions from the policy [default: deterministic, the argmax or "
                   "the clipped mean]")
@click.option("--video", "video_dir", type=click.Path(path_type=Path), default=None,
              metavar="DIR", help="record an mp4 of every episode into DIR "
                                  "(eval-episode-<i>.mp4)")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="show a progress bar on stderr")
def eval_command(run_dir: Path, episodes: int, seed: int, stochastic: bool,
                 video_dir: Path | None, progress: bool) -> None:
    """Play EPISODES whole episodes with the policy of RUN_DIR's last checkpoint.

    Prints the return's mean, std, min and max and the mean episode length (the
    returns are the env's raw rewards summed), and writes them, with every
    episode's, to RUN_DIR/eval.json.
    """
    try:
        from minions import rundir
        from minions.evaluation import evaluate

        with _steps(progress) as step:
            policy = _load(run_dir, step)
        result = evaluate(policy, episodes=episodes, seed=seed, deterministic=not stochastic,
                          video_dir=video_dir, progress=progress)
        out = run_dir / EVAL_FILE
        rundir.write_private(out, result.to_json() + "\n")
    except (MinionsError, OSError) as exc:
        fail(exc)
    mode = "stochastic" if stochastic else "deterministic"
    click.echo(f"{result.env_id}: {result.episodes} episodes, {mode}, seeds {seed}.."
               f"{seed + episodes - 1} ({result.seconds:.1f} s)")
    for name, value in (("mean return", f"{result.mean:.2f}"), ("std", f"{result.std:.2f}"),
                        ("min", f"{result.min:.2f}"), ("max", f"{result.max:.2f}"),
                        ("mean length", f"{result.mean_length:.1f}")):
        click.echo(f"  {name:12s} {value:>10s}")
    for video in result.videos:
        click.echo(f"video {video}")
    click.echo(f"wrote {out}")


@click.command("export")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--format", "fmt", required=True,
              type=click.Choice(EXPORT_FORMATS, case_sensitive=False),
              help="torchscript (torch.jit.load) or onnx (any ONNX runtime)")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="file to write [default: RUN_DIR/policy.pt or RUN_DIR/policy.onnx]")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="show what it is doing on stderr")
def export_command(run_dir: Path, fmt: str, out: Path | None, progress: bool) -> None:
    """Write RUN_DIR's policy as a self-contained deterministic module.

    It maps a batch of raw observations (float32; Atari: the uint8 4x84x84 frame
    stack) to a batch of actions (Discrete: int64 argmax; Box: float32 mean clipped
    to the bounds), the run's observation normalisation included. An ONNX file is
    checked against the PyTorch policy with onnxruntime on real env observations
    and refused if they disagree.
    """
    fmt = fmt.lower()
    out = out if out is not None else run_dir / f"policy{EXTENSIONS[fmt]}"
    try:
        from minions.export import export

        with _steps(progress) as step:
            policy = _load(run_dir, step)
            exported = export(policy, fmt, out, step=step)
        if out.resolve().parent == run_dir.resolve():
            out.chmod(0o600)  # the run folder's files are the user's alone (minions.rundir)
    except (MinionsError, OSError) as exc:
        fail(exc)
    click.echo(exported.describe())
    if fmt == "onnx":
        click.echo(f"  onnxruntime.InferenceSession({str(out)!r}).run(None, "
                   f"{{{exported.input_name!r}: obs}})[0]")
    else:
        click.echo(f"  torch.jit.load({str(out)!r})(torch.as_tensor(obs))")
