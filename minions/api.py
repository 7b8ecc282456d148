"""The Python API: train a run, continue one, and what `minions deploy` returns.

    import minions
    summary = minions.deploy(env="CartPole-v1", actors=4, budget=0.5)
    policy = minions.load_policy(summary.run_dir)
    action = policy.act(observation)

`deploy` takes the same fields as `minions deploy`: any [run] or [workload]
field by its name (`env_id`, `learning_rate`) or by its flag's name (`env`,
`lr`), a TOML file, and the chosen scheduler's options. It shows no
progress display (pass `on_round` to watch the rounds) and returns the run's
summary whatever stopped it; a bad field raises ConfigError, like the CLI's
exit code 2. The trainer and torch are imported only when it is called.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from minions.config import (
    LEGACY_SCHEDULER_FIELDS,
    RunConfig,
    WorkloadConfig,
    fields_of,
    load_config,
)
from minions.errors import ConfigError

if TYPE_CHECKING:
    from minions.trainer import RoundMetrics, RunSummary


def _names(cls: type) -> dict[str, str]:
    """Each field's name, and its flag's name where it has another (env -> env_id)."""
    names = {f.name: f.name for f in dataclasses.fields(cls)}
    names.update({f.metadata["flag"]: f.name for f in fields_of(cls) if f.metadata.get("flag")})
    return names


def split_fields(fields: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """`deploy`'s keyword fields as ([run] values, [workload] values); an unknown name
    raises ConfigError listing the known ones."""
    run_names, workload_names = _names(RunConfig), _names(WorkloadConfig)
    run_values: dict[str, Any] = {}
    workload_values: dict[str, Any] = {}
    for key, value in fields.items():
        if key in run_names:
            run_values[run_names[key]] = value
        elif key in LEGACY_SCHEDULER_FIELDS:
            run_values[key] = value  # load_config moves it into its scheduler's table
        elif key in workload_names:
            workload_values[workload_names[key]] = value
        else:
            known = sorted({*run_names, *workload_names})
            raise ConfigError(key, "is not a field of [run] or [workload]",
                              f"known fields: {', '.join(known)}")
    return run_values, workload_values


def deploy(config: str | Path | None = None, *,
           scheduler_options: Mapping[str, Any] | None = None,
           on_round: Callable[[RoundMetrics], None] | None = None,
           **fields: Any) -> RunSummary:
    """Train a policy (`minions deploy`): `config` is a TOML file, `fields` override it.

    Returns the RunSummary (`target_reached`, `cost`, `run_dir`, ...) however the
    run stopped. A Ctrl-C terminates every instance and re-raises KeyboardInterrupt;
    continue the run with `resume(run_dir)`.
    """
    from minions.trainer import Trainer

    run_values, workload_values = split_fields(fields)
    loaded = load_config(Path(config) if config is not None else None, run_values,
                         workload_values, dict(scheduler_options or {}))
    return Trainer(loaded, on_round=on_round).run()


def resume(run_dir: str | Path, *, on_round: Callable[[RoundMetrics], None] | None = None,
           **run_fields: Any) -> RunSummary:
    """Continue the run in `run_dir` from its checkpoint (`minions deploy --resume`);
    `run_fields` override its [run] fields (e.g. max_rounds, budget)."""
    from minions.trainer import Trainer

    run_values, workload_values = split_fields(run_fields)
    if workload_values:
        raise ConfigError(next(iter(workload_values)), "is a [workload] field; a resumed run "
                          "keeps its own workload", "start a new run to change it")
    return Trainer.resume(Path(run_dir), run_values, on_round=on_round).run()
