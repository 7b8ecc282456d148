"""Where a learner's update time goes: torch threads on a shared machine, and minibatch size.

Six measurements, each in its own subprocess (torch's thread pool is set
once per process), one after the other, with the 1-minute load average
printed before each:

  threads   a CartPole-sized update (4 actors x 4 envs x 512 steps, the
            default preset: 4 epochs of minibatch 512) on 1 and on 2 torch
            threads, quiet and beside a process spinning on one core, and on
            2 threads with OMP_WAIT_POLICY=PASSIVE. This is why the runtime
            fits its threads to the free CPUs (minions/runtime/cpus.py).
  minibatch a Hopper-sized update (--preset mujoco: 4 x 1024 steps, 10
            epochs) at minibatch 64, 128 and 256, each on 1 and 2 threads.
            `--profile` adds torch's profiler table for minibatch 64.
  small     bench/speed.py's minions-fast update (2 x 64 nets, 2 x 1024 steps,
            10 epochs of minibatch 64) on 1 and 2 threads, quiet and beside a
            process spinning on one core; then on 2 threads with the spinner
            starting after the first epoch, the threads kept for the call or
            re-fitted between epochs (minions.runtime.cpus.FittedThreads).
            `threads` and `small` also time the update as the runtime runs it:
            up to 2 threads, the count its ThreadChoice timed fastest in the
            first update (the median includes that one); `small` also with the
            free CPUs alone deciding (the runtime before ThreadChoice), quiet and
            beside a process busy half of every 10 ms: medians of HALF_PAIRS
            interleaved processes' medians.
  numpy     the numpy minibatch steps (minions.workload.mlp_update, the default
            for MLP policies) against torch autograd's, 1 thread, on five
            workloads: the default CartPole update, mujoco-fast's Hopper and the
            mujoco preset's Hopper, HalfCheetah and Humanoid (2 x 256, 4 x 1024
            steps); a process per update kind and repeat, interleaved.
            The other measurements time torch's update (numpy_update off), whose
            threads are what they are about.
  optimizer one optimizer step (clip the gradients' norm, then Adam) on the
            2 x 64 Hopper policy (bench/speed.py's minions-fast), 1 thread:
            torch.optim.Adam(fused=True) + clip_grad_norm_ over the parameters,
            against minions.workload.flat_adam.FlatAdam (what ppo_update uses),
            interleaved, --repeats blocks of 640 steps.
  cnn       an Atari-sized update (--preset atari: 4 actors x 8 envs x 128
            steps of 4 x 84 x 84 frames, 4 epochs of minibatch 256) with the
            paper's two CNNs and with one shared trunk (shared_trunk, the
            preset's default), on 1 and 2 threads. `--profile` adds torch's
            profiler table for the two CNNs on 2 threads.

Medians over --repeats updates or blocks (after a warm-up one). Random
observations and rewards of the right shapes: the time of an update does
not depend on their values.

    .venv/bin/python bench/learner.py                 # all six, 3 repeats
    .venv/bin/python bench/learner.py minibatch --profile
    .venv/bin/python bench/learner.py optimizer --repeats 5
    .venv/bin/python bench/learner.py numpy
    .venv/bin/python bench/learner.py cnn
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from _common import busy_note, median, table

if TYPE_CHECKING:
    from minions.runtime.cpus import ThreadChoice

SPIN = [sys.executable, "-c", "while True: pass"]
HALF_SPIN = [sys.executable, "-c", "import time\nwhile True:\n    end = time.monotonic() + 0.005\n"
             "    while time.monotonic() < end: pass\n    time.sleep(0.005)"]
"""A process busy half of every 10 ms: /proc/stat reads it as about 0.4 of a core, which
rounds to 2 free CPUs of 2, and a 2-thread update still waits at its barriers."""
HALF_PAIRS = 5
TAG = "LEARNER_RESULT "


def rollout(steps: int, envs: int, obs_dim: int, act_dim: int | None) -> dict[str, Any]:
    import numpy as np

    rng = np.random.default_rng(0)
    actions = (rng.integers(0, 2, (steps, envs)) if act_dim is None
               else rng.standard_normal((steps, envs, act_dim)).astype(np.float32))
    return {"obs": rng.standard_normal((steps, envs, obs_dim)).astype(np.float32),
            "actions": actions, "logp": rng.standard_normal((steps, envs)).astype(np.float32) - 1,
            "values": rng.standard_normal((steps, envs)).astype(np.float32),
            "rewards": rng.standard_normal((steps, envs)).astype(np.float32),
            "bootstrap": np.zeros((steps, envs), np.float32),
            "dones": rng.random((steps, envs)) < 0.01, "last_values": np.zeros(envs, np.float32)}


def frames_rollout(steps: int, envs: int, actions: int) -> dict[str, Any]:
    """`rollout` with uint8 frames (4 x 84 x 84) and Discrete actions, for the CNN."""
    import numpy as np

    batch = rollout(steps, envs, 1, None)
    rng = np.random.default_rng(1)
    batch["obs"] = rng.integers(0, 256, (steps, envs, 4, 84, 84), dtype=np.uint8)
    batch["actions"] = rng.integers(0, actions, (steps, envs))
    return batch


def optimizer_worker(repeats: int) -> None:
    """In the subprocess: time the two optimizer steps, print one tagged JSON line."""
    import torch

    from minions.config import WorkloadConfig
    from minions.workload.envs import describe
    from minions.workload.flat_adam import FlatAdam
    from minions.workload.policy import ActorCritic
    from minions.workload.ppo import make_optimizer

    torch.set_num_threads(1)
    cfg = WorkloadConfig(env_id="Hopper-v5", hidden_sizes=(64, 64))
    models = [ActorCritic(describe(cfg.env_id), cfg.hidden_sizes) for _ in range(2)]
    plain_model, flat_model = models
    plain = torch.optim.Adam(plain_model.parameters(), lr=cfg.learning_rate, eps=1e-5,
                             fused=True)
    flat = FlatAdam(flat_model, make_optimizer(flat_model, cfg))
    for p in plain_model.parameters():
        p.grad = torch.randn_like(p) * 1e-3

    def plain_step() -> None:
        torch.nn.utils.clip_grad_norm_(plain_model.parameters(), cfg.max_grad_norm)
        plain.step()

    def flat_step() -> None:
        flat.clip_grad_norm_(cfg.max_grad_norm)
        flat.step()

    flat.grad.normal_(0.0, 1e-3)
    times: dict[str, list[float]] = {"torch": [], "flat": []}
    for _ in range(repeats + 1):  # the first block warms up
        for name, step in (("torch", plain_step), ("flat", flat_step)):
            started = time.perf_counter()
            for _ in range(640):
                step()
            times[name].append((time.perf_counter() - started) / 640)
    flat.close()
    print(TAG + json.dumps({name: median(t[1:]) for name, t in times.items()}), flush=True)


def update_with_a_spinner_from_epoch_2(update: Callable[[Callable[[], None]], object],
                                      threads: int, fitted: bool, epochs: int) -> float:
    """Time one update (`update(between_epochs)`) where another process starts spinning
    on a core after the first epoch, as a process that starts mid-update does; `fitted`:
    the runtime's FittedThreads re-fits the threads between epochs, else they stay."""
    import torch

    from minions.runtime.cpus import CpuShare, FittedThreads, ThreadChoice

    torch.set_num_threads(threads)
    time.sleep(0.3)  # the last update's spinner is gone: the probe sees a quiet machine
    # the free CPUs alone (no timing of counts): what this case measures is the re-fit
    fit = FittedThreads(CpuShare(), threads, torch.set_num_threads, torch.get_num_threads,
                        epochs, ThreadChoice(recheck=0))
    spinner: list[subprocess.Popen[bytes]] = []

    def between_epochs() -> None:
        if not spinner:
            spinner.append(subprocess.Popen(SPIN))
        if fitted:
            fit.refit()

    try:
        with fit:
            started = time.perf_counter()
            update(between_epochs)
            return time.perf_counter() - started
    finally:
        for proc in spinner:
            proc.kill()
            proc.wait()


def update_on_chosen_threads(update: Callable[[Callable[[], None]], object], limit: int,
                             choice: ThreadChoice, epochs: int) -> float:
    """Time one update as the runtime runs it: FittedThreads with the learner's
    ThreadChoice (kept across updates), on at most `limit` threads."""
    import torch

    from minions.runtime.cpus import CpuShare, FittedThreads

    fit = FittedThreads(CpuShare(), limit, torch.set_num_threads, torch.get_num_threads,
                        epochs, choice)
    with fit:
        started = time.perf_counter()
        update(fit.refit)
        return time.perf_counter() - started


NUMPY_CASES = {  # name: (preset, env id, actors, observation size, action size)
    "CartPole, default": ("default", "CartPole-v1", 4, 4, None),
    "Hopper, mujoco-fast": ("mujoco-fast", "Hopper-v5", 2, 11, 3),
    "Hopper, mujoco": ("mujoco", "Hopper-v5", 4, 11, 3),
    "HalfCheetah, mujoco": ("mujoco", "HalfCheetah-v5", 4, 17, 6),
    "Humanoid, mujoco": ("mujoco", "Humanoid-v5", 4, 348, 17),
}


def worker(task: str, threads: int, minibatch: int, repeats: int, profile: bool,
           mid: str = "", update: str = "torch", case: str = "") -> None:
    """In the subprocess: time `repeats` updates, print one tagged JSON line."""
    if task == "optimizer":
        optimizer_worker(repeats)
        return
    import dataclasses

    import torch

    from minions.config import load_config
    from minions.workload.envs import describe
    from minions.workload.policy import ActorCritic
    from minions.workload.ppo import make_optimizer, ppo_update

    torch.set_num_threads(threads)
    if task == "threads":
        cfg = load_config(None, {}, {"env_id": "CartPole-v1"}).workload
        batch = rollout(cfg.steps_per_env, 4 * cfg.num_envs, 4, None)
    elif task == "small":
        cfg = load_config(None, {"preset": "mujoco"}, {
            "env_id": "Hopper-v5", "hidden_sizes": [64, 64], "normalize_obs": False,
            "scale_rewards": False}).workload
        batch = rollout(cfg.steps_per_env, 2, 11, 3)
    elif task in ("cnn", "cnn-shared"):
        cfg = load_config(None, {"preset": "atari"}, {
            "env_id": "SpaceInvadersNoFrameskip-v4", "shared_trunk": task == "cnn-shared"},
        ).workload
        batch = frames_rollout(cfg.steps_per_env, 4 * cfg.num_envs, 6)
    elif task == "numpy":
        preset, env_id, actors, obs_dim, act_dim = NUMPY_CASES[case]
        cfg = load_config(None, {"preset": preset}, {"env_id": env_id}).workload
        batch = rollout(cfg.steps_per_env, actors * cfg.num_envs, obs_dim, act_dim)
    else:
        cfg = load_config(None, {"preset": "mujoco"},
                          {"env_id": "Hopper-v5", "minibatch_size": minibatch}).workload
        batch = rollout(cfg.steps_per_env, 4, 11, 3)
    cfg = dataclasses.replace(cfg, numpy_update=update == "numpy")
    model = ActorCritic.for_workload(describe(cfg.env_id), cfg)
    optimizer = make_optimizer(model, cfg)
    ppo_update(model, optimizer, batch, cfg, 0.0, 0)  # warm-up
    times = []
    if mid in ("chosen", "fit-only"):
        from minions.runtime.cpus import ThreadChoice

        # chosen: the first update times the counts, the others keep one; fit-only: the
        # free CPUs alone, as the runtime chose before ThreadChoice
        choice = ThreadChoice(recheck=0 if mid == "fit-only" else 25)
    for seed in range(1, repeats + 1):
        if mid in ("chosen", "fit-only"):
            times.append(update_on_chosen_threads(
                lambda hook, seed=seed: ppo_update(model, optimizer, batch, cfg, 0.0, seed,
                                                   hook), threads, choice, cfg.epochs))
            continue
        if mid:
            times.append(update_with_a_spinner_from_epoch_2(
                lambda hook, seed=seed: ppo_update(model, optimizer, batch, cfg, 0.0, seed,
                                                   hook), threads, fitted=mid == "fitted",
                epochs=cfg.epochs))
            continue
        started = time.perf_counter()
        ppo_update(model, optimizer, batch, cfg, 0.0, seed)
        times.append(time.perf_counter() - started)
    if profile:
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            ppo_update(model, optimizer, batch, cfg, 0.0, repeats + 1)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15),
              file=sys.stderr)
    print(TAG + json.dumps({"median_s": median(times), "times": times}), flush=True)


def measure(task: str, threads: int, repeats: int, minibatch: int = 0, spin: bool = False,
            passive: bool = False, profile: bool = False, mid: str = "",
            half: bool = False, update: str = "torch", case: str = "") -> dict[str, Any]:
    env = dict(os.environ)
    env["OPENBLAS_NUM_THREADS"] = "1"  # as the local runtime runs numpy
    if passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    load = os.getloadavg()[0]
    spinner = subprocess.Popen(HALF_SPIN if half else SPIN) if spin or half else None
    try:
        if spinner is not None:
            time.sleep(0.5)
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", task, "--threads", str(threads),
             "--minibatch", str(minibatch), "--repeats", str(repeats),
             "--update", update, "--case", case,
             *(["--profile"] if profile else []), *(["--mid", mid] if mid else [])],
            capture_output=True, text=True, env=env)
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    if profile:
        print(proc.stderr)
    line = next(x for x in proc.stdout.splitlines() if x.startswith(TAG))
    return {**json.loads(line[len(TAG):]), "load1": load}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", nargs="?", default="all",
                        choices=("threads", "minibatch", "small", "numpy", "optimizer",
                                 "cnn", "all"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # a task or cnn-shared
    parser.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--minibatch", type=int, default=64, help=argparse.SUPPRESS)
    parser.add_argument("--mid", default="", choices=("", "fixed", "fitted", "chosen",
                                                      "fit-only"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--update", default="torch", choices=("torch", "numpy"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--case", default="", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.worker, args.threads, args.minibatch, args.repeats, args.profile, args.mid,
               args.update, args.case)
        return 0
    note = busy_note()
    if note:
        print(note)
    if args.task in ("threads", "all"):
        cases = [("1 thread, quiet", 1, False, False), ("2 threads, quiet", 2, False, False),
                 ("2 threads PASSIVE, quiet", 2, False, True),
                 ("1 thread, a core spinning", 1, True, False),
                 ("2 threads, a core spinning", 2, True, False),
                 ("2 threads PASSIVE, a core spinning", 2, True, True)]
        rows = []
        for name, threads, spin, passive in cases:
            r = measure("threads", threads, args.repeats, spin=spin, passive=passive)
            rows.append([name, f"{r['median_s']:.3f}", f"{r['load1']:.2f}"])
        r = measure("threads", 2, args.repeats, mid="chosen")
        rows.append(["up to 2 threads, timed and chosen, quiet", f"{r['median_s']:.3f}",
                     f"{r['load1']:.2f}"])
        print(table("CartPole-sized update (default preset), median s", ["case", "s", "load1"],
                    rows))
    if args.task in ("minibatch", "all"):
        rows = []
        for minibatch in (64, 128, 256):
            for threads in (1, 2):
                r = measure("minibatch", threads, args.repeats, minibatch=minibatch,
                            profile=args.profile and minibatch == 64 and threads == 1)
                rows.append([minibatch, threads, f"{r['median_s']:.3f}", f"{r['load1']:.2f}"])
        print(table("Hopper-sized update (mujoco preset), quiet, median s",
                    ["minibatch", "threads", "s", "load1"], rows))
    if args.task in ("small", "all"):
        rows = []
        for spin in (False, True):
            for threads in (1, 2):
                r = measure("small", threads, args.repeats, spin=spin)
                rows.append([threads, "a core spinning" if spin else "quiet",
                             f"{r['median_s']:.3f}", f"{r['load1']:.2f}"])
        for half in (False, True):
            # a process per measurement, the two interleaved HALF_PAIRS times: what the
            # choice times varies from process to process with the bursts' phase
            runs: dict[str, list[dict[str, Any]]] = {"fit-only": [], "chosen": []}
            for _ in range(HALF_PAIRS):
                for mid, seen in runs.items():
                    seen.append(measure("small", 2, args.repeats, mid=mid, half=half))
            for mid, seen in runs.items():
                rows.append([f"up to 2, {'free CPUs only' if mid == 'fit-only' else 'chosen'}",
                             "half a core busy" if half else "quiet",
                             f"{median([r['median_s'] for r in seen]):.3f}",
                             f"{median([r['load1'] for r in seen]):.2f}"])
        for mid in ("fixed", "fitted"):  # the spinner starts after epoch 1
            r = measure("small", 2, args.repeats, mid=mid)
            rows.append([f"2, {'re-fitted' if mid == 'fitted' else 'kept'} between epochs",
                         "a core spinning from epoch 2", f"{r['median_s']:.3f}",
                         f"{r['load1']:.2f}"])
        print(table("Hopper 2 x 64 update (minions-fast), median s",
                    ["threads", "machine", "s", "load1"], rows))
    if args.task in ("numpy", "all"):
        rows = []
        for case in NUMPY_CASES:
            seen: dict[str, list[dict[str, Any]]] = {"numpy": [], "torch": []}
            for _ in range(args.repeats):
                for update, results in seen.items():
                    results.append(measure("numpy", 1, 1, update=update, case=case))
            numpy_s, torch_s = (median([r["median_s"] for r in seen[u]]) for u in seen)
            rows.append([case, f"{numpy_s:.3f}", f"{torch_s:.3f}", f"{torch_s / numpy_s:.2f}",
                         f"{median([r['load1'] for r in seen['numpy']]):.2f}"])
        print(table("one update, 1 thread, median s: numpy steps against torch autograd",
                    ["workload", "numpy s", "torch s", "torch / numpy", "load1"], rows))
    if args.task in ("optimizer", "all"):
        r = measure("optimizer", 1, args.repeats)
        rows = [[name, f"{r[name] * 1e6:.1f}"] for name in ("torch", "flat")]
        print(table(f"one clip + Adam step on Hopper's 2 x 64 policy, us (load1 "
                    f"{r['load1']:.2f})", ["optimizer", "us"], rows))
    if args.task in ("cnn", "all"):
        rows = []
        for threads in (2, 1):
            # the two kinds interleaved, a process each per repeat (one warm-up update each)
            seen: dict[str, list[dict[str, Any]]] = {"cnn": [], "cnn-shared": []}
            for repeat in range(args.repeats):
                for kind, results in seen.items():
                    results.append(measure(kind, threads, 1, profile=args.profile
                                           and kind == "cnn" and threads == 2 and not repeat))
            two, shared = (median([r["median_s"] for r in seen[k]]) for k in seen)
            rows.append([threads, f"{two:.2f}", f"{shared:.2f}", f"{shared / two:.2f}",
                         f"{median([r['load1'] for r in seen['cnn']]):.2f}"])
        print(table("Atari-sized update (atari preset, 4,096 frames), median s",
                    ["threads", "two CNNs s", "shared trunk s", "shared / two", "load1"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
