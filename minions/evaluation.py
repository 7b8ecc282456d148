"""Play whole episodes with a policy and report their returns (`minions eval`).

As Stable-Baselines3's `evaluate_policy`: one env, episode i reset with seed
`seed + i`, each episode played to its end (termination or the env's time
limit), its return the sum of the env's raw rewards. Deterministic by default
(argmax or the clipped mean); stochastic actions are drawn from one generator
seeded with `seed`, so a stochastic evaluation is reproducible too.

Videos (`video_dir`): gymnasium's RecordVideo over an env made with
render_mode="rgb_array", one mp4 per episode. An Atari policy sees the
preprocessed frames, the video is the raw game screen. MuJoCo renders
through OpenGL: without a display, MUJOCO_GL (when unset) is set to the first
of egl and osmesa that can render here.
"""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from minions.errors import WorkloadError
from minions.inference import Policy, one_thread
from minions.workload.envs import make_env, space_info

VIDEO_PREFIX = "eval"
"""Videos are VIDEO_DIR/eval-episode-<i>.mp4 (i from 0)."""

MUJOCO_HEADLESS = ("egl", "osmesa")
"""Headless OpenGL platforms MuJoCo can render with, tried in this order."""

_MUJOCO_PROBE = """
import importlib, sys
import mujoco
ctx = importlib.import_module("mujoco." + sys.argv[1]).GLContext(16, 16)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
ctx.free()
"""


@dataclass
class EvalResult:
    """The episodes an evaluation played, and how."""

    env_id: str
    returns: list[float]
    lengths: list[int]
    deterministic: bool
    seed: int
    seconds: float = 0.0
    videos: list[str] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns)) if self.returns else math.nan

    @property
    def std(self) -> float:
        """Population std (numpy's default, as SB3's evaluate_policy)."""
        return float(np.std(self.returns)) if self.returns else math.nan

    @property
    def min(self) -> float:
        return float(np.min(self.returns)) if self.returns else math.nan

    @property
    def max(self) -> float:
        return float(np.max(self.returns)) if self.returns else math.nan

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "episodes": self.episodes,
                "deterministic": self.deterministic, "seed": self.seed,
                "mean": self.mean, "std": self.std, "min": self.min, "max": self.max,
                "mean_length": self.mean_length, **{k: v for k, v in asdict(self).items()
                                                     if k not in ("env_id", "deterministic",
                                                                  "seed")}}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def summary(self) -> str:
        mode = "deterministic" if self.deterministic else "stochastic"
        return (f"{self.env_id}: {self.episodes} episodes ({mode}, seeds {self.seed}.."
                f"{self.seed + self.episodes - 1}): return {self.mean:.2f} ± {self.std:.2f} "
                f"(min {self.min:.2f}, max {self.max:.2f}), mean length {self.mean_length:.1f}")


def evaluate(policy: Policy, episodes: int = 10, seed: int = 0, deterministic: bool = True,
             video_dir: str | os.PathLike[str] | None = None, progress: bool = False,
             env_id: str | None = None) -> EvalResult:
    """Play `episodes` whole episodes of `env_id` (default: the policy's env) with
    `policy`; see the module docstring. Raises WorkloadError when the env does not
    fit the policy or cannot render a video."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env_id = env_id or policy.env_id
    start = time.perf_counter()
    env = make_env(env_id, render_mode="rgb_array" if video_dir is not None else None)
    try:
        _check_fits(policy, env, env_id)
        if video_dir is not None:
            env = _recorder(env, Path(video_dir), env_id, seed)
        returns, lengths = _play(policy, env, episodes, seed, deterministic, progress, env_id)
    finally:
        env.close()  # writes the last video
    videos = sorted(str(p) for p in Path(video_dir).glob(f"{VIDEO_PREFIX}-episode-*.mp4")) \
        if video_dir is not None else []
    return EvalResult(env_id=env_id, returns=returns, lengths=lengths,
                      deterministic=deterministic, seed=seed,
                      seconds=time.perf_counter() - start, videos=videos)


def _check_fits(policy: Policy, env: gym.Env, env_id: str) -> None:
    space = space_info(env, env_id)
    theirs, ours = (space.obs_shape, space.discrete, space.action_dim), \
        (policy.space.obs_shape, policy.space.discrete, policy.space.action_dim)
    if theirs != ours:
        raise WorkloadError(
            f"environment {env_id!r} (observations {space.obs_shape}, "
            f"{'Discrete' if space.discrete else 'Box'}({space.action_dim}) actions) does not "
            f"fit the policy of {policy.env_id!r} (observations {policy.space.obs_shape}, "
            f"{'Discrete' if policy.space.discrete else 'Box'}({policy.space.action_dim}))")


def _play(policy: Policy, env: gym.Env, episodes: int, seed: int, deterministic: bool,
          progress: bool, env_id: str) -> tuple[list[float], list[int]]:
    rng = np.random.default_rng(seed)
    returns: list[float] = []
    lengths: list[int] = []
    with _progress(progress, episodes, env_id) as advance, \
            one_thread(not policy.space.image):
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            total, steps, done = 0.0, 0, False
            while not done:
                action = policy.act(obs, deterministic=deterministic, seed=rng)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                steps += 1
                done = bool(terminated or truncated)
            returns.append(total)
            lengths.append(steps)
            advance(total)
    return returns, lengths


@contextmanager
def _progress(enabled: bool, episodes: int, env_id: str) -> Iterator[Any]:
    """A rich progress bar over episodes on stderr (a no-op when not enabled, or when
    stderr is not a terminal)."""
    if not enabled:
        yield lambda _return: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    console = Console(stderr=True)
    bar = Progress(TextColumn(f"eval {env_id}"), BarColumn(bar_width=20), MofNCompleteColumn(),
                   TextColumn("last return {task.fields[last]}"), TimeElapsedColumn(),
                   console=console, transient=True, disable=not console.is_terminal)
    task = bar.add_task("eval", total=episodes, last="-")
    with bar:
        yield lambda ret: bar.update(task, advance=1, last=f"{ret:.2f}")


def _recorder(env: gym.Env, video_dir: Path, env_id: str, seed: int) -> gym.Env:
    """`env` wrapped to write one mp4 per episode into `video_dir`."""
    if "mujoco" in sys.modules and _is_mujoco(env):
        ensure_mujoco_rendering(env_id)
    try:
        import moviepy  # noqa: F401  (RecordVideo writes the mp4s with it)
    except ImportError as exc:
        raise WorkloadError(f"recording videos needs moviepy ({exc}); "
                            "`pip install moviepy imageio-ffmpeg`") from exc
    try:  # fail here, with the fix, rather than mid-episode (each episode resets seeded)
        env.reset(seed=seed)
        frame = env.render()
    except Exception as exc:
        if _is_mujoco(env):
            raise WorkloadError(_no_mujoco_rendering(env_id, f"{type(exc).__name__}: {exc}")
                                ) from exc
        raise WorkloadError(f"environment {env_id!r} cannot render a video frame "
                            f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(frame, np.ndarray):
        raise WorkloadError(f"environment {env_id!r} renders {type(frame).__name__} frames "
                            "with render_mode='rgb_array', not images; it cannot be recorded")
    video_dir.mkdir(parents=True, exist_ok=True)
    for old in video_dir.glob(f"{VIDEO_PREFIX}-episode-*.mp4"):
        old.unlink()  # the videos listed afterwards are this evaluation's
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos.*")
        return gym.wrappers.RecordVideo(env, str(video_dir), episode_trigger=lambda _: True,
                                        name_prefix=VIDEO_PREFIX, disable_logger=True,
                                        fps=_frames_per_second(env))


ATARI_HZ = 60
"""The Atari 2600's frame rate: a step of the preprocessed env is frame_skip of them."""


def _frames_per_second(env: gym.Env) -> int | None:
    """Real-time playback: an Atari step shows one frame of frame_skip emulator frames
    (15 a second, where ALE's metadata says 30); other envs keep their metadata's."""
    wrapper = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, gym.wrappers.AtariPreprocessing):
            return ATARI_HZ // int(wrapper.frame_skip)
        wrapper = wrapper.env
    return None


def _is_mujoco(env: gym.Env) -> bool:
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:
        return False
    return isinstance(env.unwrapped, MujocoEnv)


def ensure_mujoco_rendering(env_id: str) -> str:
    """The OpenGL platform MuJoCo renders with (MUJOCO_GL): the user's when set;
    otherwise glfw when there is a display, else the first of MUJOCO_HEADLESS that
    renders in a test process, which is then set in os.environ. Raises
    WorkloadError naming the fix when none can."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return "glfw"  # gymnasium's default
    errors = []
    for platform in MUJOCO_HEADLESS:
        problem = _probe_mujoco(platform)
        if problem is None:
            os.environ["MUJOCO_GL"] = platform
            return platform
        errors.append(f"{platform}: {problem}")
    raise WorkloadError(_no_mujoco_rendering(env_id, "; ".join(errors)))


@functools.cache
def _probe_mujoco(platform: str) -> str | None:
    """Why MuJoCo cannot render with `platform` here (None: it can), tried in a child
    process (PyOpenGL picks its platform once per process)."""
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = platform
    try:
        with tempfile.TemporaryDirectory() as scratch:  # where a failing MuJoCo writes its log
            done = subprocess.run([sys.executable, "-c", _MUJOCO_PROBE, platform], env=env,
                                  cwd=scratch, capture_output=True, text=True, timeout=60,
                                  check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if done.returncode == 0:
        return None
    error = done.stderr.split("Exception ignored in")[0]  # not the noise of __del__s after it
    lines = [line for line in error.strip().splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


def _no_mujoco_rendering(env_id: str, why: str) -> str:
    return (f"environment {env_id!r} cannot render video frames: MuJoCo found no OpenGL "
            f"platform that works here ({why}). Without a display MuJoCo renders with EGL "
            "(MUJOCO_GL=egl; needs libEGL and a GPU or Mesa: `apt-get install libegl1 "
            "libgl1-mesa-dri`) or OSMesa (MUJOCO_GL=osmesa; `apt-get install libosmesa6`); "
            "with a display or `xvfb-run`, MUJOCO_GL=glfw. Or evaluate without --video")
