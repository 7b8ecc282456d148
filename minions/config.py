"""Typed, validated run configuration: defaults < preset < TOML file < flags.

Every field carries its help text (which becomes `--help`) and a check;
`load_config` raises ConfigError naming the field, the bad value and the fix.
Nothing here does I/O at import.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from minions.errors import ConfigError

T = typing.TypeVar("T")

Validator = Callable[[Any], str | None]
"""A config field's check: the problem with a value ("must be > 0"), or None if it is fine."""


def opt(default: Any, help: str, check: Validator | None = None, flag: str | None = None) -> Any:
    """A config field: its default, its help text, and an optional check
    that returns a problem description (or None when the value is fine)."""
    return field(default=default, metadata={"help": help, "check": check, "flag": flag})


def positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def unit_interval(v: Any) -> str | None:
    return None if 0 <= v <= 1 else "must be in [0, 1]"


def at_least(lo: int) -> Validator:
    return lambda v: None if v >= lo else f"must be >= {lo}"


def one_of(*choices: str) -> Validator:
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


# ----------------------------------------------------------------------------- workload


MAX_POLICY_PARAMS = 20_000_000
"""The most values (parameters and statistics) a policy may hold, actor and critic
together: 80 MB of float32 weights. The paper's networks are far below it: 2 x 256
MLPs hold 0.1-0.3M for MuJoCo's observations, the Atari CNN 2M for 4 x 84 x 84 frames.
Checked here on the hidden layers alone, and with the env's spaces by
minions.workload.policy.policy_size before any policy is built."""


def hidden_layer_parameters(hidden: tuple[int, ...]) -> int:
    """Parameters between the hidden layers of both networks (a lower bound on the
    policy's size, whatever the env)."""
    return 2 * sum(a * b + b for a, b in itertools.pairwise(hidden))


def _check_hidden_sizes(v: tuple[int, ...]) -> str | None:
    if not (v and len(v) <= 16 and all(0 < h <= 16384 for h in v)):
        return "needs 1 to 16 widths, each in 1..16384"
    size = hidden_layer_parameters(v)
    if size > MAX_POLICY_PARAMS:
        return (f"gives the policy and critic {size:,} parameters between their hidden "
                f"layers alone, more than the {MAX_POLICY_PARAMS:,} a policy may hold "
                f"(use fewer or narrower layers, e.g. 256,256)")
    return None


@dataclass
class WorkloadConfig:
    """What is trained and how: the environment, the policy and PPO.

    Sent to every function as JSON, so actors and the learner agree on it.
    """

    env_id: str = opt("CartPole-v1", "gymnasium environment id", flag="env")
    num_envs: int = opt(4, "environments each actor steps in one batch", positive)
    steps_per_env: int = opt(512, "steps each actor takes per environment per round", positive)
    hidden_sizes: tuple[int, ...] = opt(
        (64, 64), "hidden layer widths of the policy and of the critic (tanh MLPs)",
        _check_hidden_sizes,
    )
    shared_trunk: bool = opt(False, "image observations: one CNN under the policy's and the "
                                    "critic's linear heads (CleanRL's and SB3's Atari "
                                    "network; a learner step about 2x faster) instead of the "
                                    "paper's two CNNs")
    learning_rate: float = opt(3e-3, "Adam learning rate of the policy and critic", positive, "lr")
    gamma: float = opt(0.99, "discount factor", unit_interval)
    gae_lambda: float = opt(0.97, "GAE lambda", unit_interval)
    clip_coef: float = opt(0.4, "PPO surrogate clip parameter", positive)
    vf_coef: float = opt(0.5, "value loss coefficient", non_negative)
    ent_coef: float = opt(0.0, "entropy bonus coefficient", non_negative)
    kl_coef: float = opt(0.0, "initial KL penalty coefficient (adapted toward kl_target)",
                         non_negative)
    kl_target: float = opt(0.01, "KL target of the adaptive KL penalty", positive)
    epochs: int = opt(4, "passes over the round's batch per update", positive)
    minibatch_size: int = opt(512, "samples per gradient step", positive)
    max_grad_norm: float = opt(0.5, "global gradient-norm clip", positive)
    normalize_advantages: bool = opt(True, "normalise advantages per minibatch")
    normalize_obs: bool = opt(False, "normalise observations by running statistics "
                                     "(kept by the driver, the same for every function)")
    scale_rewards: bool = opt(False, "divide rewards by the running std of the discounted return")
    clip_rewards: bool = opt(False, "train on the sign of each reward (Atari); episode returns "
                                    "are reported raw")
    log_std_init: float = opt(0.0, "initial log std of the Gaussian policy (Box actions)")
    terminal_on_life_loss: bool = opt(False, "a lost life ends the learner's returns while the "
                                             "game goes on and is scored whole (Atari: SB3's "
                                             "and CleanRL's EpisodicLifeEnv)")
    continue_episodes: bool = opt(False, "episodes go on across rounds: an actor returns its "
                                         "envs' states and the next round's actors restore "
                                         "them (minions.workload.carry); off, every round "
                                         "starts new episodes")
    anneal_lr: bool = opt(False, "decay the learning rate linearly from learning_rate in round 1 "
                                 "toward 0 at run.max_rounds (CleanRL's anneal_lr)")
    numpy_update: bool = opt(True, "take an MLP policy's minibatch steps in numpy with the "
                                   "gradients written out (minions.workload.mlp_update: "
                                   "3x faster on Hopper's 2 x 64 nets); off, or for the "
                                   "CNN, torch autograd takes them")

    def learning_rate_at(self, round_k: int, max_rounds: int) -> float:
        """The learning rate of round k's update (1-based) in a run of max_rounds."""
        if not self.anneal_lr:
            return self.learning_rate
        return self.learning_rate * max(0.0, 1.0 - (round_k - 1) / max_rounds)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> WorkloadConfig:
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError("workload", f"not valid JSON: {exc}") from exc
        if not isinstance(raw, dict):
            raise ConfigError("workload", "must be a JSON object")
        return build(cls, raw, "workload")


PRESETS: dict[str, dict[str, Any]] = {
    # The WorkloadConfig defaults: tuned to solve CartPole-v1 in the fewest rounds with
    # 4 actors, then their 2 x 256 nets cut to 2 x 64 for wall time (2026-12-21: 5, 5, 6,
    # 5, 6, 5, 7, 6, 6, 7 rounds over seeds 0-9 in 4.4-5.5 s, the 2 x 256 nets 5-8 rounds in
    # 7-12 s, their learner 0.55-0.72 s a round against 0.14 s; see docs/design.md).
    "default": {},
    # Table 1 of the paper, workload column (RLlib's PPO defaults).
    "paper": {
        "hidden_sizes": [256, 256],  # the paper's networks
        "learning_rate": 5e-5,
        "gamma": 0.99,
        "minibatch_size": 256,
        "clip_coef": 0.3,
        "kl_coef": 0.2,
        "kl_target": 0.01,
        "ent_coef": 0.0,
        "vf_coef": 1.0,
        "epochs": 30,          # RLlib's num_sgd_iter default
        "gae_lambda": 1.0,     # RLlib's lambda default
    },
    # MuJoCo (Hopper, HalfCheetah, Humanoid): the paper's 2 x 256 tanh networks with
    # CleanRL's continuous-control PPO (normalised observations and rewards, log std 0,
    # lr 3e-4, gamma 0.99, lambda 0.95, 10 epochs of minibatch 64). rl-zoo's Hopper recipe
    # (log std -2, lr 1e-4, gamma 0.999) stood still at ~1,000 for 1M steps here, in
    # minions and in SB3 alike; this one hops (bench/README.md, quality). An actor's envs
    # restart every round, so each steps 1024 (a whole 1000-step episode fits); 4 actors
    # make rounds of 4096 env steps.
    "mujoco": {
        "num_envs": 1, "steps_per_env": 1024, "hidden_sizes": [256, 256],
        "normalize_obs": True, "scale_rewards": True, "log_std_init": 0.0,
        "learning_rate": 3e-4, "gamma": 0.99, "gae_lambda": 0.95, "clip_coef": 0.2,
        "epochs": 10, "minibatch_size": 64, "ent_coef": 0.0, "vf_coef": 0.5,
        "max_grad_norm": 0.5,
    },
    # MuJoCo to a first good policy fast: SB3's PPO defaults for continuous control (2 x 64
    # tanh networks, raw observations and rewards, the value loss weighted 1.0 * 0.5 * MSE
    # as SB3 weighs it: with CleanRL's 0.5 * 0.5 * MSE Hopper took 131k / 131k / 188k env
    # steps to 1,000, with this 74k / 123k / 131k). With 2 actors (one per core here) a
    # round is SB3's 2,048 steps: Hopper-v5 reached a deterministic 1,000 in a median
    # 31.0 s against SB3's 84.9 s over seeds 0-5 with the numpy learner (72.3 s against
    # 138.2 s on a slower VM with torch's; bench/README.md). At 1M steps seeds 0-2 ended
    # at 3,602 / 3,418 / 2,344 (SB3's defaults 2,258 / 2,836 / 2,825), swinging by
    # hundreds between evaluations on the way.
    "mujoco-fast": {
        "num_envs": 1, "steps_per_env": 1024, "hidden_sizes": [64, 64],
        "normalize_obs": False, "scale_rewards": False, "log_std_init": 0.0,
        "learning_rate": 3e-4, "gamma": 0.99, "gae_lambda": 0.95, "clip_coef": 0.2,
        "epochs": 10, "minibatch_size": 64, "ent_coef": 0.0, "vf_coef": 1.0,
        "max_grad_norm": 0.5,
    },
    # Atari (ALE/...-v5 or ...NoFrameskip-v4): the CNN, CleanRL's Atari PPO settings
    # (8 envs x 128 steps, clipped rewards, 4 epochs of minibatch 256: 4 per 1,024
    # samples, the learning rate annealed to 0, a lost life terminal for the learner
    # as EpisodicLifeEnv makes it). Games go on across rounds
    # (continue_episodes): with every round starting new games, 128 steps would end none
    # and the policy would never see a game past its first 512 frames. One CNN under
    # both heads, as CleanRL's network (the paper's two CNNs: preset paper, or
    # shared_trunk = false).
    "atari": {
        "num_envs": 8, "steps_per_env": 128, "clip_rewards": True, "continue_episodes": True,
        "shared_trunk": True,
        "anneal_lr": True, "terminal_on_life_loss": True,
        "learning_rate": 2.5e-4, "gamma": 0.99, "gae_lambda": 0.95, "clip_coef": 0.1,
        "epochs": 4, "minibatch_size": 256, "ent_coef": 0.01, "vf_coef": 0.5,
        "max_grad_norm": 0.5,
    },
}


# ----------------------------------------------------------------------------- run


@dataclass
class RunConfig:
    """How a run is deployed: backend, actors, stop rules, money and limits."""

    backend: str = opt("local", "backend plugin that runs the functions (see `minions backends`)")
    preset: str = opt("default", "workload preset: default (fast CartPole), paper (Table 1), "
                                 "mujoco (Hopper, HalfCheetah, Humanoid), mujoco-fast "
                                 "(the same tasks to a first good policy sooner) or atari",
                      one_of(*PRESETS))
    actors: int = opt(4, "actors per round (the fixed scheduler's I_k)", positive)
    max_actors: int = opt(32, "I_max: the most actors any round may get", positive)
    scheduler: str = opt("fixed", "scheduler plugin that picks the actors of each round "
                                  "(fixed, max, increase, decrease, adapt, minions); its "
                                  "options are the [scheduler.NAME] table")
    target: float | None = opt(None, "stop when the round's mean episode reward reaches this "
                                     "(default: the env's reward_threshold)")
    budget: float = opt(1.0, "USD the run may spend; no round starts that could exceed it",
                        positive)
    max_rounds: int = opt(200, "stop after this many rounds", positive)
    seed: int = opt(0, "seed of the run (envs, sampling, minibatches)", non_negative)
    runs_root: str = opt("runs", "folder that holds one subfolder per run")
    run_name: str | None = opt(None, "name of the run folder (default: a timestamp)")
    actor_vcpus: float = opt(1.0, "vCPUs of one actor function", positive)
    actor_memory_gb: float = opt(1.5, "memory (GB) of one actor function", positive)
    learner_vcpus: float = opt(2.0, "vCPUs of the learner function", positive)
    learner_memory_gb: float = opt(4.0, "memory (GB) of the learner function", positive)
    learner_gpus: int = opt(0, "GPUs of the learner function", non_negative)
    keep_warm: int = opt(-1, "instances per role kept warm after a call (-1: all, 0: none)",
                         at_least(-1))
    warm_ttl_s: float = opt(60.0, "seconds a released instance stays warm", non_negative)
    prewarm: bool = opt(True, "predictive pre-warming: while the learner trains, start the actors "
                              "the scheduler forecasts for the next round and stop warm ones "
                              "beyond it (needs keep_warm != 0)")
    launch_timeout_s: float = opt(120.0, "seconds an instance may take to become ready", positive)
    call_timeout_s: float = opt(60.0, "time limit of one Sample or Learn call", positive)
    round_deadline_s: float | None = opt(
        None, "seconds into a round's sampling after which stragglers are cancelled (and "
              "billed) once the quorum of actors has finished (default: wait for all)", positive)
    quorum: float = opt(1.0, "fraction of a round's actors whose rollouts must arrive before "
                             "the round deadline may cancel the rest",
                        lambda v: None if 0 < v <= 1 else "must be in (0, 1]")
    call_retries: int = opt(1, "times a failed or timed-out call is retried on a new instance",
                            non_negative)
    idle_limit_s: float = opt(180.0, "a function exits after this long without a call", positive)
    max_lifetime_s: float = opt(7200.0, "a function exits after this long in any case", positive)
    tls: bool = opt(False, "serve every call over TLS pinned to a per-run certificate "
                           "(always on for backends whose functions have public addresses)")
    checkpoint_every: int = opt(1, "write a checkpoint every N rounds", positive)
    progress: bool = opt(True, "show the live progress display")
    tensorboard: bool = opt(True, "write TensorBoard scalars per round to RUN_DIR/tb "
                                  "(`tensorboard --logdir runs`)")
    eval_every: int = opt(0, "every N rounds, play eval_episodes deterministic episodes in "
                             "the driver and log their mean (0: never)", non_negative)
    eval_episodes: int = opt(10, "episodes of each evaluation during training", positive)
    stop_on: str = opt("train", "what the target is judged on: train (the round's mean "
                                "episode reward) or eval (the last evaluation's mean, as "
                                "SB3's EvalCallback; needs eval_every)", one_of("train", "eval"))


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    workload: WorkloadConfig = field(default_factory=WorkloadConfig)
    backend_options: dict[str, Any] = field(default_factory=dict)
    """The `[backend.<name>]` table of the TOML file, passed to the backend as is."""
    scheduler_options: dict[str, Any] = field(default_factory=dict)
    """The `[scheduler.<run.scheduler>]` table with the flags' values over it; the
    scheduler's own Options dataclass checks it (`minions.scheduling.load_scheduler`)."""


LEGACY_SCHEDULER_FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "schedule_step": ("step", ("increase", "decrease")),
    "schedule_every": ("every", ("increase", "decrease")),
    "adapt_window": ("window", ("adapt",)),
    "scheduler_model": ("model", ("minions",)),
    "scheduler_sample": ("sample", ("minions",)),
}
"""The [run] fields of config version 1 that became built-in schedulers' options:
old name -> (its key in [scheduler.NAME], the schedulers that read it). Their flags
(--adapt-window, ...) stay as aliases, and version-1 records and files still load."""


# ----------------------------------------------------------------------------- loading


def fields_of(cls: type) -> list[dataclasses.Field[Any]]:
    return [f for f in dataclasses.fields(cls) if f.metadata.get("help")]


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _resolve(cls: type, f: dataclasses.Field[Any]) -> Any:
    return _hints(cls)[f.name]


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Convert a TOML or flag value to the field's type, or raise ConfigError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        none = value is None or (isinstance(value, str) and value.lower() in ("", "none"))
        if none and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], name)
    if origin is tuple:
        items = [i.strip() for i in value.split(",")] if isinstance(value, str) else value
        if not isinstance(items, list | tuple):
            raise ConfigError(name, f"{value!r} is not a list", "give e.g. [64, 64] or 64,64")
        return tuple(_coerce(i, args[0], name) for i in items if i != "")
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(name, f"{value!r} is not a table", "give a [table] or {k = v}")
        return value
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(name, f"{value!r} is not true or false")
    if hint is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ConfigError(name, f"{value!r} is not an integer")
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(name, f"{value!r} is not an integer") from None
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(name, f"{value!r} is not a number")
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ConfigError(name, f"{value!r} is not a number") from None
        if not math.isfinite(number):
            raise ConfigError(name, f"{value!r} is not a finite number")
        return number
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(name, f"{value!r} is not a string")
        return value
    return value


def build(cls: type, values: Mapping[str, Any], section: str) -> Any:
    """Build dataclass `cls` from defaults overridden by `values`, checking each field."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}", "is not a known field",
                          f"known fields: {', '.join(sorted(known))}")
    kwargs = {}
    for name, f in known.items():
        full = f"{section}.{name}"
        if name in values:
            kwargs[name] = _coerce(values[name], _resolve(cls, f), full)
        check = f.metadata.get("check")
        value = kwargs.get(name, f.default)
        if check is not None and value is not None:
            problem = check(value)
            if problem:
                raise ConfigError(full, f"{value!r} {problem}")
    return cls(**kwargs)


def plugin_options(cls: type[T], section: str, raw: Mapping[str, Any],
                   env: Mapping[str, str] | None = None, env_prefix: str | None = None,
                   aliases: Mapping[str, tuple[str, ...]] | None = None) -> T:
    """A plugin's options dataclass from its table (`[backend.NAME]`, `[scheduler.NAME]`,
    named by `section`) and, for backends, the environment.

    The table wins; then `env_prefix + FIELD` in capitals (MINIONS_AWS_CLUSTER);
    then the variables `aliases` names for a field (AWS_REGION), first set
    first. An empty variable counts as unset. Each value is converted to its
    field's type (the same rules as [run] and [workload]); an error names the
    key, or the variable a bad value came from, and an unknown key lists the
    known ones. Cross-field checks stay with the backend.
    """
    env = {} if env is None else env
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"{section}.{unknown[0]}", "is not a known option",
                          f"known: {', '.join(sorted(known))}")
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for name in known - set(raw):
        variables = ((env_prefix + name.upper(),) if env_prefix else ()) \
            + tuple((aliases or {}).get(name, ()))
        variable = next((v for v in variables if env.get(v, "") != ""), None)
        if variable is not None:
            values[name] = _coerce(env[variable], hints[name], variable)
    values.update(raw)
    return typing.cast(T, build(cls, values, section))


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("--config", f"file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("--config", f"{path} is not valid TOML: {exc}") from exc


CONFIG_VERSION = 2
"""Version of the config formats (TOML `config_version`, a run's config.json).
2 moved the schedulers' options from [run] to [scheduler.NAME] tables;
version-1 files and records still load (LEGACY_SCHEDULER_FIELDS)."""

READABLE_VERSIONS = (1, 2)


def _check_version(data: Mapping[str, Any], where: str) -> int:
    found = data.get("config_version", CONFIG_VERSION)
    if found not in READABLE_VERSIONS:
        raise ConfigError("config_version", f"{where} is config version {found!r}; this "
                          f"minions reads versions "
                          f"{', '.join(str(v) for v in READABLE_VERSIONS)}",
                          "use the minions version that wrote it, or rewrite the file for "
                          "this one (see `minions deploy --help`)")
    return int(found)


def _pop_legacy(values: dict[str, Any]) -> dict[str, Any]:
    """Take the version-1 scheduler fields out of [run] values."""
    return {name: values.pop(name) for name in LEGACY_SCHEDULER_FIELDS if name in values}


def _refuse_legacy(run_table: Mapping[str, Any], where: str) -> None:
    for name in LEGACY_SCHEDULER_FIELDS:
        if name in run_table:
            key, schedulers = LEGACY_SCHEDULER_FIELDS[name]
            raise ConfigError(f"run.{name}", f"moved out of [run] in config version 2 ({where})",
                              f"write `{key} = ...` in "
                              f"{' or '.join(f'[scheduler.{s}]' for s in schedulers)}, "
                              f"or say config_version = 1")


def _scheduler_table(scheduler: str, table: Mapping[str, Any], *legacy: Mapping[str, Any],
                     overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The chosen scheduler's options: its table, then version-1 fields (old records,
    alias flags) that belong to it, then `overrides` (--scheduler-option)."""
    if not isinstance(table, dict):
        raise ConfigError(f"scheduler.{scheduler}", "must be a table",
                          f"write [scheduler.{scheduler}] with key = value lines")
    out = dict(table)
    for values in legacy:
        for name, value in values.items():
            key, schedulers = LEGACY_SCHEDULER_FIELDS[name]
            if scheduler in schedulers:
                out[key] = value
    out.update(overrides or {})
    return out


def run_config_record(config: Config, run_id: str) -> dict[str, Any]:
    """What a run directory's config.json holds: enough to resume the run exactly."""
    from minions import __version__

    return {"config_version": CONFIG_VERSION, "minions": __version__, "run_id": run_id,
            "run": dataclasses.asdict(config.run),
            "workload": dataclasses.asdict(config.workload),
            "backend": config.backend_options,
            "scheduler": {config.run.scheduler: config.scheduler_options}}


def _check_run(run: RunConfig) -> None:
    """The [run] checks that involve more than one field."""
    if run.actors > run.max_actors and run.scheduler in ("fixed", "increase", "decrease"):
        raise ConfigError("run.actors", f"{run.actors} is more than run.max_actors "
                          f"({run.max_actors})", "raise --max-actors or lower --actors")
    if run.stop_on == "eval" and run.eval_every == 0:
        raise ConfigError("run.stop_on", "is eval, but no round evaluates (eval_every is 0)",
                          "give --eval-every N (e.g. 1), or --stop-on train")


def load_run_config(run_dir: Path, run_overrides: Mapping[str, Any] | None = None
                    ) -> tuple[Config, str]:
    """The Config and run id a run was started with (for `--resume`), checked again.

    `run_overrides` may use the version-1 scheduler fields (the alias flags); a
    version-1 record's own are moved into its scheduler's table."""
    path = run_dir / "config.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError("--resume", f"{path} does not exist",
                          "give the folder of a run: runs/<run id>") from None
    except json.JSONDecodeError as exc:
        raise ConfigError("--resume", f"{path} is not valid JSON: {exc}") from exc
    version = _check_version(data, str(path))
    run_values, overrides = dict(data["run"]), dict(run_overrides or {})
    recorded = _pop_legacy(run_values) if version == 1 else {}
    flags = _pop_legacy(overrides)
    run = build(RunConfig, {**run_values, **overrides}, "run")
    _check_run(run)
    workload = build(WorkloadConfig, data["workload"], "workload")
    tables = data.get("scheduler", {}) if version >= 2 else {}
    scheduler = _scheduler_table(run.scheduler, tables.get(run.scheduler, {}), recorded, flags)
    return Config(run=run, workload=workload, backend_options=dict(data["backend"]),
                  scheduler_options=scheduler), str(data["run_id"])


def load_config(
    file: Path | None = None,
    run_overrides: Mapping[str, Any] | None = None,
    workload_overrides: Mapping[str, Any] | None = None,
    scheduler_overrides: Mapping[str, Any] | None = None,
) -> Config:
    """Merge defaults < preset < TOML file < flags into a checked Config.

    The TOML file has a `[run]` table, a `[workload]` table, `[backend.<name>]`
    and `[scheduler.<name>]` tables. `run_overrides` may use the version-1
    scheduler fields (the alias flags: --adapt-window, ...); `scheduler_overrides`
    (--scheduler-option) fill the chosen scheduler's table, over both.
    """
    data = read_toml(file) if file else {}
    version = _check_version(data, str(file))
    unknown = sorted(set(data) - {"config_version", "run", "workload", "backend", "scheduler"})
    if unknown:
        raise ConfigError(unknown[0], "is not a known table",
                          "use [run], [workload], [backend.NAME], [scheduler.NAME] (and "
                          f"config_version = {CONFIG_VERSION})")
    run_table = dict(data.get("run", {}))
    if version == 1:
        from_file = _pop_legacy(run_table)
    else:
        _refuse_legacy(run_table, str(file))
        from_file = {}
    overrides = dict(run_overrides or {})
    flags = _pop_legacy(overrides)
    run = build(RunConfig, {**run_table, **overrides}, "run")
    workload_values = {**PRESETS[run.preset], **data.get("workload", {}),
                       **(workload_overrides or {})}
    workload = build(WorkloadConfig, workload_values, "workload")
    _check_run(run)
    backend_tables = data.get("backend", {})
    options = backend_tables.get(run.backend, {})
    if not isinstance(options, dict):
        raise ConfigError(f"backend.{run.backend}", "must be a table")
    scheduler_tables = data.get("scheduler", {})
    if not isinstance(scheduler_tables, dict):
        raise ConfigError("scheduler", "must hold [scheduler.NAME] tables",
                          "put the scheduler's name in [run] scheduler = NAME and its "
                          "options in [scheduler.NAME]")
    scheduler = _scheduler_table(run.scheduler, scheduler_tables.get(run.scheduler, {}),
                                 from_file, flags, overrides=scheduler_overrides)
    return Config(run=run, workload=workload, backend_options=dict(options),
                  scheduler_options=scheduler)
