"""Time to quality on one machine: minions against Stable-Baselines3 PPO, interleaved.

For each task and seed, one run after the other (never two at once): minions on
the local backend, then SB3 PPO with its defaults, then SB3 PPO with rl-zoo's
tuned settings (`--sb3 defaults,zoo` picks which). Both sides are judged the same
way: a deterministic evaluation of --eval-episodes episodes (seeded, on a
separate env) every --eval-every env steps, and the time a run spent before an
evaluation is the wall time from spawning its process, minus every earlier
evaluation (the evaluations are the bench's, not training).

  minions  `minions deploy --backend local --no-progress --preset P --seed S
           --eval-every K --eval-episodes E --max-rounds R` in a subprocess;
           K rounds = --eval-every env steps, R rounds = --steps. The curve is
           read from metrics.jsonl: a round's time is its `elapsed` minus the
           earlier rounds' `eval_time`, plus the process's start (spawn to exit
           minus the last round's elapsed and every evaluation: imports,
           backend start and teardown are charged to the run).
  SB3      PPO in a subprocess of this script, torch threads --sb3-threads,
           an EvalCallback-like callback that times itself; `defaults` is
           PPO("MlpPolicy", env) with 1 env and nothing changed, `zoo` is
           rl-baselines3-zoo's hyperparams/ppo.yml entry for the task
           (VecNormalize where it says normalize: true; the evaluation env
           uses the training statistics, as the zoo's own evaluation does).

With --stop-at T a run stops at its first evaluation >= T (the time-to-quality
goal); without it every run takes --steps env steps (the final-quality goal).

Reported per task: per seed and as the median over seeds, the time and env
steps to the first evaluation >= --threshold, the final and best evaluation, the
training return (the mean raw return of the training games that ended since the
previous evaluation: many games where an evaluation has a few, which is what
shows learning on Atari) at the first and last evaluation, and minions' time
over each SB3 configuration's (below 1: minions is faster). The curves
(evaluation against env steps and against time, training return against env
steps) are written as PNGs to --plots, the table to bench/README.md between its
speed markers (--readme).

    .venv/bin/pip install -q -e '.[bench]'                 # SB3 2.9.2
    .venv/bin/python bench/speed.py --task hopper --seeds 3 --stop-at 1000 \\
        --out runs/bench/speed-hopper.json --plots bench/results --readme
    .venv/bin/python bench/speed.py --task hopper --steps 1000000 --seeds 3   # final quality
    .venv/bin/python bench/speed.py --task spaceinvaders --steps 100000 --seeds 1
    .venv/bin/python bench/speed.py --quick     # Hopper, 2 tiny runs each: a smoke test

Run it on a quiet machine: each run uses every CPU. The load average at the
start and the end of every run is recorded beside its numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import textwrap
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from _common import (
    REPO,
    busy_note,
    fmt,
    machine,
    median,
    minions_command,
    parse_pairs,
    table,
    write_json,
)

from minions.config import load_config

RESULT_TAG = "SB3_RESULT "
README = REPO / "bench" / "README.md"


@dataclass(frozen=True)
class Task:
    env_id: str
    preset: str
    threshold: float
    """The evaluation return the time-to-quality goal is measured at."""
    zoo: dict[str, Any] = field(default_factory=dict)
    """rl-baselines3-zoo's hyperparams/ppo.yml entry (the -v3 one for MuJoCo)."""
    atari: bool = False


# rl-baselines3-zoo, hyperparams/ppo.yml (Hopper-v3, HalfCheetah-v3, atari). Both MuJoCo
# entries use normalize: true, log_std_init=-2, ortho_init=False, ReLU, 256 x 256.
_ZOO_MUJOCO_NET = {"log_std_init": -2.0, "ortho_init": False, "activation": "relu",
                   "net_arch": [256, 256]}
TASKS: dict[str, Task] = {
    "hopper": Task("Hopper-v5", "mujoco", 1000.0, {
        "normalize": True, "n_envs": 1, "batch_size": 32, "n_steps": 512, "gamma": 0.999,
        "learning_rate": 9.80828e-05, "ent_coef": 0.00229519, "clip_range": 0.2,
        "n_epochs": 5, "gae_lambda": 0.99, "max_grad_norm": 0.7, "vf_coef": 0.835671,
        **_ZOO_MUJOCO_NET}),
    "halfcheetah": Task("HalfCheetah-v5", "mujoco", 1500.0, {
        "normalize": True, "n_envs": 1, "batch_size": 64, "n_steps": 512, "gamma": 0.98,
        "learning_rate": 2.0633e-05, "ent_coef": 0.000401762, "clip_range": 0.1,
        "n_epochs": 20, "gae_lambda": 0.92, "max_grad_norm": 0.8, "vf_coef": 0.58096,
        **_ZOO_MUJOCO_NET}),
    # One step is 4 frames on both sides (minions' AtariPreprocessing, SB3's AtariWrapper).
    "spaceinvaders": Task("SpaceInvadersNoFrameskip-v4", "atari", 400.0, {
        "n_envs": 8, "n_steps": 128, "n_epochs": 4, "batch_size": 256,
        "learning_rate": "lin_2.5e-4", "clip_range": "lin_0.1", "vf_coef": 0.5,
        "ent_coef": 0.01}, atari=True),
}


# ----------------------------------------------------------------------------- SB3 (subprocess)


def _schedule(value: Any) -> Any:
    """rl-zoo's "lin_X": X decayed linearly to 0 over the run (SB3's progress_remaining)."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda progress_remaining: progress_remaining * start
    return value


def _sb3_envs(task: Task, n_envs: int, seed: int, normalize: bool) -> tuple[Any, Any]:
    from stable_baselines3.common.env_util import make_atari_env, make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize, VecTransposeImage

    if task.atari:
        import ale_py
        import gymnasium

        gymnasium.register_envs(ale_py)  # SB3 makes the ALE ids by name
        env = VecFrameStack(make_atari_env(task.env_id, n_envs=n_envs, seed=seed), 4)
        evaluation = VecFrameStack(make_atari_env(task.env_id, n_envs=1, seed=seed + 10_000), 4)
        return VecTransposeImage(env), VecTransposeImage(evaluation)
    env = make_vec_env(task.env_id, n_envs=n_envs, seed=seed)
    evaluation = make_vec_env(task.env_id, n_envs=1, seed=seed + 10_000)
    if normalize:
        env = VecNormalize(env)
        evaluation = VecNormalize(evaluation, training=False, norm_reward=False)
    return env, evaluation


def sb3_worker(args: argparse.Namespace) -> None:
    """Train one SB3 PPO run with a timed evaluation curve; print one tagged JSON line."""
    import torch

    torch.set_num_threads(args.sb3_threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    task = TASKS[args.task]
    hp = dict(task.zoo) if args.sb3_config == "zoo" else {}
    n_envs = int(hp.pop("n_envs", 8 if task.atari else 1))
    env, eval_env = _sb3_envs(task, n_envs, args.seed, bool(hp.pop("normalize", False)))
    policy_kwargs: dict[str, Any] = {}
    for key in ("log_std_init", "ortho_init", "net_arch"):
        if key in hp:
            policy_kwargs[key] = hp.pop(key)
    if hp.pop("activation", None) == "relu":
        policy_kwargs["activation_fn"] = torch.nn.ReLU
    hp = {k: _schedule(v) for k, v in hp.items()}
    model = PPO("CnnPolicy" if task.atari else "MlpPolicy", env, seed=args.seed, device="cpu",
                verbose=0, policy_kwargs=policy_kwargs or None, **hp)
    spawned_at = args.spawned_at
    curve: list[dict[str, float]] = []

    class TimedEval(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.eval_s = 0.0
            self.next_at = args.eval_every
            self.window: list[float] = []  # training games finished since the last point

        def _on_step(self) -> bool:
            # Monitor sits under the Atari and normalising wrappers: raw returns, whole games
            self.window += [float(i["episode"]["r"]) for i in self.locals.get("infos", [])
                            if "episode" in i]
            if self.num_timesteps < self.next_at:
                return True
            self.next_at += args.eval_every
            t0 = time.time()
            train_s = t0 - spawned_at - self.eval_s
            sync_envs_normalization(self.training_env, eval_env)
            returns, _ = evaluate_policy(self.model, eval_env, n_eval_episodes=args.eval_episodes,
                                         deterministic=True, return_episode_rewards=True)
            self.eval_s += time.time() - t0
            mean = float(sum(returns) / len(returns))
            curve.append({"env_steps": int(self.num_timesteps), "train_s": train_s,
                          "eval_mean": mean, "eval_std": _std(returns),
                          **train_window(self.window)})
            print(json.dumps(curve[-1]), file=sys.stderr, flush=True)  # progress, in the log
            self.window = []
            return not (args.stop_at is not None and mean >= args.stop_at)

    timed = TimedEval()
    model.learn(total_timesteps=args.steps, callback=timed)
    result = {"env_steps": int(model.num_timesteps), "curve": curve, "eval_s": timed.eval_s,
              "torch_threads": torch.get_num_threads(), "n_envs": n_envs}
    print(RESULT_TAG + json.dumps(result), flush=True)


def train_window(returns: list[float]) -> dict[str, Any]:
    """A curve point's training return: the mean raw return of the training episodes
    that ended since the previous point (many games, where the evaluation has a few)."""
    return {"train_mean": sum(returns) / len(returns) if returns else None,
            "train_episodes": len(returns)}


def _std(values: Any) -> float:
    values = [float(v) for v in values]
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


def run_sb3(config: str, seed: int, args: argparse.Namespace, logs: Path) -> dict[str, Any]:
    spawned_at = time.time()
    cmd = [sys.executable, os.path.abspath(__file__), "--sb3-worker", "--task", args.task,
           "--sb3-config", config, "--seed", str(seed), "--steps", str(args.steps),
           "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
           "--sb3-threads", str(args.sb3_threads), "--spawned-at", repr(spawned_at)]
    if args.stop_at is not None:
        cmd += ["--stop-at", str(args.stop_at)]
    log = logs / f"sb3-{config}-{args.task}-seed{seed}.log"
    with log.open("w") as stderr:  # the worker's curve points land here as they come
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    wall = time.time() - spawned_at
    with log.open("a") as out:
        out.write(proc.stdout)
    lines = [x for x in proc.stdout.splitlines() if x.startswith(RESULT_TAG)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"SB3 {config} seed {seed} failed (exit {proc.returncode}):\n"
                           f"{log.read_text()[-3000:]}")
    result = json.loads(lines[-1][len(RESULT_TAG):])
    result["wall_s"] = wall
    result["train_wall_s"] = wall - result["eval_s"]
    return result


# ----------------------------------------------------------------------------- minions


def minions_config(args: argparse.Namespace, variant: str, root: Path) -> tuple[Path, int]:
    """A TOML file with the task's preset and the variant's workload and run changes, and
    the env steps of one of its rounds (checked by minions' own loader first)."""
    task = TASKS[args.task]
    changes = args.variants[variant]
    run = {"preset": task.preset, **changes["run"]}
    workload = {"env_id": task.env_id, **changes["workload"]}
    config = load_config(None, run, workload)
    path = root / f"speed-{args.task}-{variant}.toml"
    path.write_text("config_version = 2\n" + _toml_table("run", run)
                    + _toml_table("workload", workload))
    return path, config.run.actors * config.workload.num_envs * config.workload.steps_per_env


def run_minions(variant: str, seed: int, args: argparse.Namespace, runs_root: Path,
                logs: Path) -> dict[str, Any]:
    config, round_steps = minions_config(args, variant, runs_root)
    every = max(1, round(args.eval_every / round_steps))
    rounds = max(1, math.ceil(args.steps / round_steps))
    name = f"speed-{args.task}-{variant}-seed{seed}-{int(time.time())}"
    cmd = [*minions_command(), "deploy", "--backend", "local", "--no-progress",
           "--no-tensorboard", "--config", str(config), "--runs-root", str(runs_root),
           "--run-name", name, "--seed", str(seed), "--max-rounds", str(rounds),
           "--eval-every", str(every), "--eval-episodes", str(args.eval_episodes),
           *args.minions_arg]
    if args.stop_at is not None:
        cmd += ["--stop-on", "eval", "--target", str(args.stop_at)]
    else:
        cmd += ["--target", "1e9"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (logs / f"{variant}-{args.task}-seed{seed}.log").write_text(proc.stdout + proc.stderr)
    run_dir = runs_root / name
    if proc.returncode not in (0, 1) or not (run_dir / "summary.json").exists():
        raise RuntimeError(f"minions seed {seed} failed (exit {proc.returncode}):\n"
                           f"{(proc.stdout + proc.stderr)[-3000:]}")
    metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()
               if x.strip()]
    eval_s = sum(m["eval_time"] for m in metrics)
    last = metrics[-1]
    # what the run did outside its rounds: spawn, imports, backend start, teardown
    outside = wall - eval_s - (last["elapsed"] - (eval_s - last["eval_time"]))
    curve, evals_before, window = [], 0.0, []
    for m in metrics:
        if m["reward_mean"] is not None:  # the raw returns of the round's finished episodes
            window += [m["reward_mean"]] * m["episodes"]
        if m["eval_reward_mean"] is not None:
            curve.append({"env_steps": m["total_env_steps"],
                          "train_s": outside + m["elapsed"] - evals_before,
                          "eval_mean": m["eval_reward_mean"], "eval_std": m["eval_reward_std"],
                          **train_window(window)})
            window = []
        evals_before += m["eval_time"]
    return {"config": config.read_text(), "env_steps": last["total_env_steps"], "curve": curve,
            "eval_s": eval_s,
            "wall_s": wall, "train_wall_s": wall - eval_s, "outside_rounds_s": outside,
            "rounds": len(metrics), "eval_every_rounds": every,
            "actors": median([m["actors"] for m in metrics]),
            "learn_s": sum(m["learn_time"] for m in metrics),
            "round_s": sum(m["round_time"] for m in metrics), "command": cmd,
            "exit_code": proc.returncode}


# ----------------------------------------------------------------------------- results


def first_at(curve: list[dict[str, float]], threshold: float) -> dict[str, float] | None:
    return next((p for p in curve if p["eval_mean"] >= threshold), None)


def score(result: dict[str, Any], threshold: float) -> dict[str, Any]:
    """The figures of one run: time and steps to the threshold, final and best eval."""
    curve = result["curve"]
    hit = first_at(curve, threshold)
    return {"reached": hit is not None,
            "time_to_threshold_s": hit["train_s"] if hit else None,
            "steps_to_threshold": hit["env_steps"] if hit else None,
            "final_eval": curve[-1]["eval_mean"] if curve else None,
            "best_eval": max((p["eval_mean"] for p in curve), default=None),
            "train_returns": [p.get("train_mean") for p in curve],
            "env_steps": result["env_steps"], "train_wall_s": result["train_wall_s"]}


def systems(args: argparse.Namespace) -> list[str]:
    return [*args.variants, *(f"sb3-{c}" for c in args.sb3)]


def run_one(system: str, seed: int, args: argparse.Namespace, root: Path, logs: Path
            ) -> dict[str, Any]:
    load_start = os.getloadavg()[0]
    if system in args.variants:
        result = run_minions(system, seed, args, root, logs)
    else:
        result = run_sb3(system.removeprefix("sb3-"), seed, args, logs)
    result["load_1min_start_end"] = [load_start, os.getloadavg()[0]]
    result.update(score(result, args.threshold))
    return result


def bound(run: dict[str, Any]) -> tuple[float, bool]:
    """A run's time to the threshold, or (when it never got there) its whole training
    time as a lower bound: (seconds, censored)."""
    t = run["time_to_threshold_s"]
    return (t, False) if t is not None else (run["train_wall_s"], True)


def censored_median_value(values: list[tuple[float, str]]) -> tuple[float, str]:
    """The median of values some of which are bounds ("<" or ">" beside them, sorted as
    their value), and the bound's sign when a bound is in the middle ("" if none)."""
    ordered = sorted(values, key=lambda v: v[0])
    middle = ordered[(len(ordered) - 1) // 2: len(ordered) // 2 + 1]
    value = sum(v for v, _ in middle) / len(middle)
    return value, next((k for _, k in middle if k), "")


def censored_median(values: list[tuple[float, str]]) -> str:
    if not values:
        return "-"
    value, kind = censored_median_value(values)
    return f"{kind}{value:.2f}"


def ratio_of_medians(mine: list[dict[str, Any]], theirs: list[dict[str, Any]]) -> str:
    """minions' median time over SB3's: unlike the per-seed ratios it does not pair
    seed i of one library with seed i of the other, whose random streams differ."""
    (a, a_cut), (b, b_cut) = (censored_median_value(
        [(t, ">" if cut else "") for t, cut in map(bound, runs)]) for runs in (mine, theirs))
    kind = "?" if a_cut and b_cut else (">" if a_cut else ("<" if b_cut else ""))
    return f"{kind}{a / b:.2f}"


def seed_ratio(mine: dict[str, Any], theirs: dict[str, Any]) -> tuple[float, str]:
    """minions' time over SB3's for one seed; "<" when only minions got there (SB3's
    time is a lower bound), ">" when only SB3 did."""
    (a, a_cut), (b, b_cut) = bound(mine), bound(theirs)
    kind = "" if a_cut == b_cut else ("<" if b_cut else ">")
    if a_cut and b_cut:
        kind = "?"
    return a / b, kind


def summary_rows(results: dict[str, list[dict[str, Any]]], args: argparse.Namespace
                 ) -> list[list[str]]:
    rows = []
    for system, runs in results.items():
        times = [bound(r) for r in runs]
        rows.append([
            system, f"{sum(not cut for _, cut in times)}/{len(runs)}",
            " / ".join(f"> {t:.1f}" if cut else f"{t:.1f}" for t, cut in times),
            censored_median([(t, ">" if cut else "") for t, cut in times]).replace(">", "> "),
            " / ".join(fmt(r["steps_to_threshold"]) for r in runs),
            " / ".join(fmt(r["final_eval"], 0) for r in runs),
            fmt(median([r["final_eval"] for r in runs if r["final_eval"] is not None]), 0),
            " / ".join(train_change(r) for r in runs),
            " / ".join(f"{r['load_1min_start_end'][0]:.1f}-{r['load_1min_start_end'][1]:.1f}"
                       for r in runs)])
    return rows


def train_change(run: dict[str, Any]) -> str:
    """The training return at the first and the last curve point that has one."""
    returns = [x for x in run.get("train_returns", []) if x is not None]
    return f"{returns[0]:.0f} -> {returns[-1]:.0f}" if returns else "-"


def ratio_rows(results: dict[str, list[dict[str, Any]]], args: argparse.Namespace
               ) -> list[list[str]]:
    """Per minions variant and SB3 configuration: the per-seed time ratios, their
    median, and the ratio of the median times (below 1: minions is faster)."""
    rows = []
    for mine in args.variants:
        for theirs in (s for s in results if s not in args.variants):
            ratios = [seed_ratio(a, b) for a, b in
                      zip(results[mine], results[theirs], strict=False)]
            rows.append([f"{mine} / {theirs}",
                         " / ".join(f"{k}{v:.2f}" for v, k in ratios),
                         censored_median(ratios),
                         ratio_of_medians(results[mine], results[theirs])])
    return rows


HEADER = ["system", "reached", "time to eval >= T (s), per seed", "median (s)",
          "env steps to T", "final eval", "median final",
          "training return, first -> last point", "load 1-min (start-end)"]
RATIO_HEADER = ["time ratio", "per seed", "median", "of the median times"]


def markdown(title: str, rows: list[list[str]], ratios: list[list[str]]) -> str:
    out = [f"**{title}**", ""]
    for header, body in ((HEADER, rows), (RATIO_HEADER, ratios)):
        out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        out += ["| " + " | ".join(r) + " |" for r in body] + [""]
    out.append("A run that never reached the threshold counts its whole training time as a "
               "lower bound (`>`); a ratio is then a bound too (`<`: only minions got there).")
    return "\n".join(out)


def plot_curves(results: dict[str, list[dict[str, Any]]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    for i, (system, runs) in enumerate(results.items()):
        color = f"C{i}"
        for j, r in enumerate(runs):
            steps = [p["env_steps"] for p in r["curve"]]
            secs = [p["train_s"] for p in r["curve"]]
            means = [p["eval_mean"] for p in r["curve"]]
            label = system if j == 0 else None
            axes[0].plot(steps, means, color=color, alpha=0.8, label=label)
            axes[1].plot(secs, means, color=color, alpha=0.8, label=label)
            trained = [(p["env_steps"], p["train_mean"]) for p in r["curve"]
                       if p.get("train_mean") is not None]  # absent in older JSON
            if trained:
                axes[2].plot(*zip(*trained, strict=True), color=color, alpha=0.8, label=label)
    for ax, xlabel, ylabel in zip(
            axes, ("env steps", "wall seconds, evaluations excluded", "env steps"),
            ("deterministic evaluation return", "deterministic evaluation return",
             "training return (games since the previous point)"), strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(textwrap.fill(title, 110), fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


def update_readme(key: str, text: str, readme: Path = README) -> None:
    """Put `text` between `<!-- speed:KEY -->` and `<!-- /speed:KEY -->` in the README
    (appended under the speed section when the markers are not there yet)."""
    begin, end = f"<!-- speed:{key} -->", f"<!-- /speed:{key} -->"
    body = readme.read_text()
    block = f"{begin}\n{text}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    body = pattern.sub(lambda _: block, body) if pattern.search(body) else (
        body.rstrip("\n") + "\n\n" + block + "\n")
    readme.write_text(body)
    print(f"updated {readme} ({key})")


# ----------------------------------------------------------------------------- main


def parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=sorted(TASKS), default="hopper")
    parser.add_argument("--quick", action="store_true",
                        help="smoke test: 1 seed, 8192 steps, evaluation every 4096 steps "
                             "of 2 episodes, minions 2 epochs")
    parser.add_argument("--seeds", type=int, default=None,
                        help="how many seeds: FIRST..FIRST+N-1 (default 3)")
    parser.add_argument("--first-seed", type=int, default=0, metavar="FIRST",
                        help="the first seed (default 0): fresh seeds check settings chosen "
                             "on others")
    parser.add_argument("--steps", type=int, default=None,
                        help="env steps a run may take (default 300000)")
    parser.add_argument("--stop-at", type=float, default=None,
                        help="stop a run at its first evaluation >= this (default: never)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="the evaluation return times are reported at (default: "
                             "--stop-at, else the task's: Hopper 1000)")
    parser.add_argument("--eval-every", type=int, default=None,
                        help="env steps between evaluations (default 8192)")
    parser.add_argument("--eval-episodes", type=int, default=None,
                        help="deterministic episodes per evaluation (default 10)")
    parser.add_argument("--sb3", default="defaults,zoo",
                        help="SB3 configurations, comma-separated: defaults, zoo")
    parser.add_argument("--sb3-threads", type=int, default=None,
                        help="torch threads of SB3 (default 1 for the MLP tasks, as minions' "
                             "learner uses on a 64 x 64 net; Atari: 2)")
    parser.add_argument("--workload", action="append", default=[], metavar="KEY=VALUE",
                        help="minions workload change over the task's preset, repeatable "
                             "(e.g. --workload minibatch_size=256)")
    parser.add_argument("--run", action="append", default=[], metavar="KEY=VALUE",
                        help="minions run-config change, repeatable (e.g. --run actors=8)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                        help="another minions system beside the preset's, repeatable: its "
                             "name and workload keys, `run.KEY` for run keys (e.g. "
                             "fast:hidden_sizes=[64,64],run.actors=2)")
    parser.add_argument("--no-preset", action="store_true",
                        help="leave out the plain preset's minions row (--variant rows only)")
    parser.add_argument("--minions-arg", action="append", default=[],
                        help="extra argument for `minions deploy` (repeatable)")
    parser.add_argument("--runs-root", default=None,
                        help="keep minions run folders and logs here (default: a temp folder)")
    parser.add_argument("--out", default=None, help="write the results as JSON to this path")
    parser.add_argument("--plots", default=None, help="write the curves as PNG to this folder")
    parser.add_argument("--label", default="",
                        help="added to the README section's and the PNG's name, so a run of "
                             "other settings does not replace an earlier one")
    parser.add_argument("--readme", action="store_true",
                        help="write the table into bench/README.md between its speed markers")
    parser.add_argument("--table-from", default=None, metavar="JSON",
                        help="run nothing: rebuild the tables, plots and README table from "
                             "a JSON file an earlier --out wrote")
    parser.add_argument("--merge-into", default=None, metavar="JSON",
                        help="run only the systems this command names and add their runs to "
                             "an earlier --out JSON of the same task, steps and evaluations "
                             "(e.g. SB3 beside a long minions run made before), then write "
                             "the tables as one run; with --no-preset no minions row is run")
    parser.add_argument("--sb3-worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--sb3-config", default="defaults", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--spawned-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    task = TASKS[args.task]
    args.sb3 = [c for c in args.sb3.split(",") if c]
    bad = sorted(set(args.sb3) - {"defaults", "zoo"})
    if bad:
        parser.error(f"--sb3 takes defaults and zoo, not {', '.join(bad)}")
    args.seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    args.steps = args.steps or (8192 if args.quick else 300_000)
    args.eval_every = args.eval_every or (4096 if args.quick else 8192)
    args.eval_episodes = args.eval_episodes or (2 if args.quick else 10)
    args.threshold = args.threshold if args.threshold is not None else (
        args.stop_at if args.stop_at is not None else task.threshold)
    args.sb3_threads = args.sb3_threads or (2 if task.atari else 1)
    base = {"workload": {k: _value(v) for k, v in parse_pairs(args.workload).items()},
            "run": {k: _value(v) for k, v in parse_pairs(args.run).items()}}
    if args.quick:
        base["workload"].setdefault("epochs", 2)
    args.variants = {} if args.no_preset else {"minions": base}
    for spec in args.variant:
        name, sep, pairs = spec.partition(":")
        if not sep or not name:
            parser.error(f"--variant takes NAME:KEY=VALUE,..., got {spec!r}")
        changes = {"workload": dict(base["workload"]), "run": dict(base["run"])}
        for key, value in parse_pairs(_split_pairs(pairs)).items():
            table_name, _, field_name = key.rpartition(".")
            changes["run" if table_name == "run" else "workload"][field_name] = _value(value)
        args.variants[f"minions-{name}"] = changes
    if not args.variants and not args.merge_into:
        parser.error("--no-preset needs at least one --variant (or --merge-into)")
    return args


def _toml_table(name: str, values: dict[str, Any]) -> str:
    """One TOML table of plain values (JSON spells numbers, booleans, strings and lists
    the way TOML reads them)."""
    return f"[{name}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items())


def _split_pairs(text: str) -> list[str]:
    """KEY=VALUE pairs split at the commas outside brackets (lists hold commas too)."""
    pairs, depth, current = [], 0, ""
    for char in text:
        depth += {"[": 1, "]": -1}.get(char, 0)
        if char == "," and depth == 0:
            pairs.append(current)
            current = ""
        else:
            current += char
    return [p for p in [*pairs, current] if p]


def _value(text: str) -> Any:
    """A --workload/--run value as TOML would read it (numbers, booleans, lists)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.sb3_worker:
        sb3_worker(args)
        return 0
    if args.table_from:
        saved = json.loads(Path(args.table_from).read_text())
        for key in ("task", "seeds", "steps", "stop_at", "threshold", "eval_episodes"):
            setattr(args, key, saved["settings"][key])
        args.first_seed = saved["settings"].get("first_seed", 0)  # older JSON: seeds from 0
        args.variants = {k: v for k, v in saved["settings"]["variants"].items()}
        args.measured_at = saved["machine"]["time"]
        finish(saved["results"], args)
        return 0
    args.measured_at = machine()["time"]
    note = busy_note()
    if note:
        print(note)
    results: dict[str, list[dict[str, Any]]] = {s: [] for s in systems(args)}

    def report(s: str, seed: int, r: dict[str, Any]) -> None:
        print(f"  {s:15s} seed {seed}: {r['env_steps']:>9,} steps, train wall "
              f"{r['train_wall_s']:7.1f} s, eval >= {args.threshold:g} at "
              f"{fmt(r['time_to_threshold_s'], 1)} s ({fmt(r['steps_to_threshold'])} steps), "
              f"final eval {fmt(r['final_eval'], 1)}, load {r['load_1min_start_end'][0]:.2f}",
              flush=True)

    saved = json.loads(Path(args.merge_into).read_text()) if args.merge_into else None
    if saved:
        check_mergeable(saved, args)
        args.variants = {**saved["settings"]["variants"], **args.variants}
    with tempfile.TemporaryDirectory(prefix="minions-speed-") as tmp:
        root = Path(args.runs_root) if args.runs_root else Path(tmp)
        logs = root / "bench-logs"
        logs.mkdir(parents=True, exist_ok=True)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            for system in results:  # interleaved: every system once per seed
                result = run_one(system, seed, args, root, logs)
                results[system].append(result)
                report(system, seed, result)
    if saved:
        results = {**saved["results"], **results}
    finish(results, args)
    return 0


def check_mergeable(saved: dict[str, Any], args: argparse.Namespace) -> None:
    """Refuse to merge runs whose task, length or evaluations differ: one table would
    then compare unlike things."""
    keys = ("task", "seeds", "first_seed", "steps", "stop_at", "eval_every", "eval_episodes")
    differ = [f"{k}: {saved['settings'].get(k, 0)!r} there, {getattr(args, k)!r} here"
              for k in keys if saved["settings"].get(k, 0) != getattr(args, k)]
    if differ:
        raise SystemExit(f"--merge-into {args.merge_into}: the runs differ ({'; '.join(differ)}); "
                         "give this command the same --task, --seeds, --first-seed, --steps, "
                         "--stop-at, --eval-every and --eval-episodes")


def finish(results: dict[str, list[dict[str, Any]]], args: argparse.Namespace) -> None:
    """Print the tables; write the JSON, the PNG and the README table as asked."""
    task = TASKS[args.task]
    stop = f", stopped at eval >= {args.stop_at:g}" if args.stop_at is not None else ""
    title = (f"{task.env_id}: time to a deterministic {args.eval_episodes}-episode evaluation "
             f">= {args.threshold:g}, seeds {args.first_seed}-{args.first_seed + args.seeds - 1}"
             f", at most {args.steps:,} env "
             f"steps{stop}")
    rows, ratios = summary_rows(results, args), ratio_rows(results, args)
    print()
    print(table(title, HEADER, rows))
    if ratios:
        print(table("minions' time over SB3's (below 1: minions is faster)", RATIO_HEADER,
                    ratios))
    if not args.table_from:
        write_json(args.out, {"bench": "speed", "task": args.task, "machine": machine(),
                              "settings": {k: v for k, v in vars(args).items()
                                           if not k.startswith("sb3_worker")},
                              "results": results})
    key = f"{args.task}-{'to' + format(args.stop_at, 'g') if args.stop_at else args.steps}"
    if args.label:
        key += f"-{args.label}"
    if args.plots:
        plot_curves(results, title, Path(args.plots) / f"speed-{key}.png")
    if args.readme:
        update_readme(key, markdown(title, rows, ratios) + f"\n\n{args.measured_at}, "
                      f"{os.cpu_count()} CPUs."
                      + (f" Curves: `{Path(args.plots) / f'speed-{key}.png'}`."
                         if args.plots else ""))


if __name__ == "__main__":
    raise SystemExit(main())
