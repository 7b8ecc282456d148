"""Environments by name, with the checks the policies need.

An env id names something known to make an environment, in one of four
forms; nothing else is imported or called:

  - a registered gymnasium id: `CartPole-v1`, `Hopper-v5`, `ALE/SpaceInvaders-v5`,
    `SpaceInvadersNoFrameskip-v4` (Atari ids load ale-py on demand);
  - `package.module:Name-v0`: gymnasium's own form, which imports the module
    (so it can register its envs) and makes the registered id;
  - `package.module:Class`, where Class is a gymnasium.Env subclass (checked
    before anything is called);
  - `minions.envs:NAME`: a factory declared as one, an entry point NAME in the
    `minions.envs` group of an installed distribution
    (`[project.entry-points."minions.envs"] NAME = "package.module:function"`).

A plain function named as `module:function` is refused: a callable named on
the command line (`os:abort`, `signal:pause`) would run in the driver and in
every function. Every env is made through gymnasium, so it gets the same
checks and wrappers as a registered one.

Where modules come from. The driver imports an env module from its
installed packages or, when the module's top-level package is not
installed, from the folder it runs in (only that package: the user chose
to run there). A function imports only the env modules its driver's config
names (MINIONS_ENV_MODULES, checked before any import), never from its
working directory (the runtime runs with `python -P`); the driver passes
the folders where it found them (MINIONS_ENV_PATH), searched for those
top-level packages only. On the local backend that makes a user's module
load in every function; a container needs it installed in its image.

Atari games (anything whose entry point is ale-py's) get the standard
preprocessing: no-op starts (up to 30), frame skip 4 with max-pooling,
84x84 grayscale, and a stack of the last 4 frames, as uint8 (4, 84, 84);
each step's info says whether it lost a life (`LifeLoss`).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import inspect
import os
import sys
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np

from minions.errors import WorkloadError

ATARI_FRAME_STACK = 4
ATARI_SCREEN = 84
ATARI_NOOP_MAX = 30

ENTRY_POINT_GROUP = "minions.envs"
"""Entry-point group of declared env factories; `minions.envs:NAME` names one."""
ACCEPTED_FORMS = (
    "Accepted env ids: a registered gymnasium id (CartPole-v1, ALE/Pong-v5); "
    "module:EnvId-v0 (importing the module registers that id); module:Class (a "
    f"gymnasium.Env subclass); {ENTRY_POINT_GROUP}:NAME (a factory declared as entry point "
    f"NAME in the {ENTRY_POINT_GROUP!r} group)"
)


@dataclass(frozen=True)
class SpaceInfo:
    """What the policy needs to know about an environment's spaces."""

    obs_shape: tuple[int, ...]
    discrete: bool
    action_dim: int
    """Number of actions (Discrete) or the action vector's length (Box)."""
    action_low: np.ndarray | None = None
    action_high: np.ndarray | None = None
    reward_threshold: float | None = None
    image: bool = False
    """Observations are uint8 images (C, H, W): the CNN policy, frames sent as uint8."""

    @property
    def obs_dtype(self) -> type[np.generic]:
        return np.uint8 if self.image else np.float32


class _EnvFolders(importlib.abc.MetaPathFinder):
    """Finds the named top-level env packages in their folders, and nothing else.

    Putting a whole folder on sys.path would let every module in it shadow
    an installed one; this finder serves only the names it was given.
    """

    def __init__(self) -> None:
        self.folders: dict[str, tuple[str, ...]] = {}
        self.look_in_cwd = True
        """False in a function: its working directory is never searched."""

    def find_spec(self, fullname: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        folders = self.folders.get(fullname) if path is None else None
        if not folders:
            return None
        return importlib.machinery.PathFinder.find_spec(fullname, list(folders))

    def add(self, names: Iterable[str], folders: Sequence[str]) -> None:
        for name in names:
            self.folders[name] = tuple(dict.fromkeys((*self.folders.get(name, ()), *folders)))
        if self not in sys.meta_path:
            sys.meta_path.insert(0, self)
        importlib.invalidate_caches()


_FOLDERS = _EnvFolders()


def _top(module_name: str) -> str:
    return module_name.partition(".")[0]


def limit_env_imports(modules: Sequence[str], folders: Sequence[str]) -> frozenset[str]:
    """Make this process a function's: it imports only the env `modules`, each from
    the installed packages or from `folders` (their top-level packages only),
    never from the working directory. Returns the allowed set, for check_env_allowed."""
    _FOLDERS.look_in_cwd = False
    if modules and folders:
        _FOLDERS.add({_top(m) for m in modules}, folders)
    return frozenset(modules)


def _module_name(env_id: str, module_name: str) -> str:
    if not all(part.isidentifier() for part in module_name.split(".")):
        raise WorkloadError(f"environment {env_id!r}: {module_name!r} is not a module name. "
                            f"{ACCEPTED_FORMS}")
    return module_name


def _declared(env_id: str, name: str) -> EntryPoint:
    """The entry point that declares factory `name` (read from metadata: nothing imported)."""
    found = {ep.value: ep for ep in entry_points(group=ENTRY_POINT_GROUP, name=name)}
    if not found:
        have = ", ".join(sorted(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)))
        raise WorkloadError(
            f"environment {env_id!r}: no env factory named {name!r} is declared here "
            f"(declared: {have or 'none'}); declare it in the distribution that holds it, "
            f'`[project.entry-points."{ENTRY_POINT_GROUP}"] {name} = "package.module:function"` '
            "in its pyproject.toml, and install it (in the function image too)")
    if len(found) > 1:
        raise WorkloadError(f"environment {env_id!r}: {name!r} is declared {len(found)} times "
                            f"({', '.join(sorted(found))}); uninstall all but one")
    [ep] = found.values()
    return ep


def env_modules(env_id: str) -> tuple[str, ...]:
    """The modules that making `env_id` imports (none for a registered id); nothing
    is imported to find out."""
    if ":" not in env_id:
        return ()
    module_name, _, attr = env_id.partition(":")
    if module_name == ENTRY_POINT_GROUP:
        return (_module_name(env_id, _declared(env_id, attr).module),)
    return (_module_name(env_id, module_name),)


def check_env_allowed(env_id: str, allowed: Collection[str]) -> None:
    """Refuse, before any import, an env whose module is not one of `allowed`."""
    for module_name in env_modules(env_id):
        if module_name not in allowed:
            raise WorkloadError(
                f"environment {env_id!r} imports module {module_name!r}, which this function "
                "may not import: a function imports only the env modules its driver's config "
                f"names (MINIONS_ENV_MODULES: {', '.join(sorted(allowed)) or 'none'}); run "
                "the driver with this env id and it passes the module to its functions")


def env_access(env_id: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """What lets a function import `env_id`'s module, and only it: the modules
    (MINIONS_ENV_MODULES) and the folders this process found their top-level
    packages in (MINIONS_ENV_PATH); both empty for a registered id."""
    modules = env_modules(env_id)
    folders: dict[str, None] = {}
    for top in dict.fromkeys(_top(m) for m in modules):
        try:
            spec = importlib.util.find_spec(top)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            continue
        if spec.submodule_search_locations:
            folders.update((str(Path(p).parent), None) for p in spec.submodule_search_locations)
        elif spec.has_location and spec.origin:
            folders[str(Path(spec.origin).parent)] = None
    return modules, tuple(folders)


def function_settings(env_id: str) -> dict[str, str]:
    """`env_access` as the runtime's variables (none for a registered id)."""
    modules, folders = env_access(env_id)
    if not modules:
        return {}
    return {"MINIONS_ENV_MODULES": ",".join(modules),
            "MINIONS_ENV_PATH": os.pathsep.join(folders)}


def _register_ale(env_id: str) -> None:
    """Register ale-py's games (ALE/..., ...NoFrameskip-v4) if it is installed."""
    try:
        import ale_py
    except ImportError as exc:
        if env_id.startswith("ALE/") or "NoFrameskip" in env_id:
            raise WorkloadError(
                f"environment {env_id!r} needs ale-py, which is not installed ({exc}); "
                "`pip install ale-py opencv-python-headless`"
            ) from exc
        return
    gym.register_envs(ale_py)


def _import(env_id: str, module_name: str) -> ModuleType:
    """Import an env module; in the driver, a top-level package that is not
    installed is looked for in the working directory (that package only)."""
    _module_name(env_id, module_name)
    top = _top(module_name)
    try:
        try:
            return importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            cwd = os.getcwd()
            if not (_FOLDERS.look_in_cwd and exc.name == top
                    and importlib.machinery.PathFinder.find_spec(top, [cwd]) is not None):
                raise
            _FOLDERS.add([top], [cwd])
            return importlib.import_module(module_name)
    except ImportError as exc:
        if _FOLDERS.look_in_cwd:
            where = (f"The driver imports an env module from its installed packages or, when "
                     f"its top-level package {top!r} is not installed, from the folder it runs "
                     f"in ({os.getcwd()}): install it, or run from the folder that holds "
                     f"{top}/ or {top}.py")
        else:
            folders = _FOLDERS.folders.get(top, ())
            where = ("A function imports env modules from its installed packages and from the "
                     "folders its driver found them in (MINIONS_ENV_PATH: "
                     f"{os.pathsep.join(folders) or 'none'}), never from its working directory; "
                     "on a container backend, install the module in the function image")
        raise WorkloadError(
            f"environment {env_id!r}: module {module_name!r} cannot be imported ({exc}). "
            f"{where}") from exc


def _is_env_class(target: object) -> bool:
    return (inspect.isclass(target) and issubclass(target, gym.Env)
            and not issubclass(target, gym.Wrapper) and target is not gym.Env
            and not inspect.isabstract(target))


def _refusal(env_id: str, module_name: str, attr: str, target: object) -> WorkloadError:
    """Why `target` is not an env, and what would be."""
    if inspect.isclass(target) and issubclass(target, gym.Wrapper):
        what = f"{attr!r} is a gymnasium.Wrapper, which needs an env to wrap"
    elif inspect.isclass(target):
        what = f"{attr!r} is a class that is not a concrete gymnasium.Env subclass"
    elif callable(target):
        what = (f"{attr!r} is a {type(target).__name__}: minions calls a function only when "
                f"it is declared as an env factory. Declare it as an entry point, "
                f'`[project.entry-points."{ENTRY_POINT_GROUP}"] NAME = "{module_name}:{attr}"` '
                f"in its distribution's pyproject.toml, and use {ENTRY_POINT_GROUP}:NAME; or "
                f"register a gymnasium id for it in {module_name} (`gymnasium.register("
                f'id="MyEnv-v0", entry_point={attr})`) and use {module_name}:MyEnv-v0')
    else:
        what = f"{attr!r} is a {type(target).__name__}, not a gymnasium.Env subclass"
    return WorkloadError(f"environment {env_id!r} is refused: {what}. {ACCEPTED_FORMS}")


def _resolve_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """The EnvSpec that `env_id` names (see the module docstring); nothing is
    called until it is known to make an env."""
    if ":" not in env_id:
        return _registered(env_id)
    module_name, _, attr = env_id.partition(":")
    if module_name == ENTRY_POINT_GROUP:
        return _declared_spec(env_id, attr)
    module = _import(env_id, module_name)
    if attr in gym.registry:
        return gym.registry[attr]
    target = getattr(module, attr, None) if attr.isidentifier() else None
    if target is None:
        raise WorkloadError(
            f"environment {env_id!r}: module {module_name!r} has no attribute {attr!r} "
            f"and registers no gymnasium id of that name. {ACCEPTED_FORMS}")
    if not _is_env_class(target):
        raise _refusal(env_id, module_name, attr, target)
    return gym.envs.registration.EnvSpec(id=f"{module_name}.{attr}", entry_point=target)


def _declared_spec(env_id: str, name: str) -> gym.envs.registration.EnvSpec:
    ep = _declared(env_id, name)
    _import(env_id, ep.module)
    try:
        target = ep.load()
    except (ImportError, AttributeError) as exc:
        raise WorkloadError(f"environment {env_id!r}: entry point {name} = {ep.value!r} "
                            f"cannot be loaded ({exc}); fix the declaration") from exc
    if not callable(target):
        raise WorkloadError(f"environment {env_id!r}: entry point {name} = {ep.value!r} is a "
                            f"{type(target).__name__}; declare a function that returns an env")
    return gym.envs.registration.EnvSpec(id=f"{ENTRY_POINT_GROUP}.{name}",
                                         entry_point=_entry_point(env_id, target))


def _registered(env_id: str) -> gym.envs.registration.EnvSpec:
    if env_id not in gym.registry:
        _register_ale(env_id)
    try:
        return gym.spec(env_id)
    except gym.error.Error as exc:
        raise WorkloadError(
            f"unknown environment id {env_id!r}: {exc}. Check the spelling "
            "(e.g. CartPole-v1, Hopper-v5, ALE/SpaceInvaders-v5) or install the package "
            f"that registers it. {ACCEPTED_FORMS}"
        ) from exc


def _entry_point(env_id: str, target: Callable[..., Any]) -> Callable[..., gym.Env]:
    def make(**kwargs: Any) -> gym.Env:
        env = target(**kwargs)
        if not isinstance(env, gym.Env):
            raise WorkloadError(
                f"environment {env_id!r} returned a {type(env).__name__}, not a gymnasium.Env"
            )
        return env
    return make


def is_atari(spec: gym.envs.registration.EnvSpec) -> bool:
    entry = spec.entry_point
    return isinstance(entry, str) and entry.startswith("ale_py")


def make_env(env_id: str, render_mode: str | None = None) -> gym.Env:
    """The env `env_id` names; `render_mode` ("rgb_array" for videos) is passed to
    gymnasium (for Atari, to the raw game under the preprocessing)."""
    spec = _resolve_spec(env_id)
    kwargs: dict[str, Any] = {} if render_mode is None else {"render_mode": render_mode}
    try:
        if is_atari(spec):
            return _make_atari(spec, render_mode)
        return gym.make(spec, **kwargs)
    except WorkloadError:
        raise
    except gym.error.Error as exc:
        raise WorkloadError(f"environment {env_id!r} could not be made: {exc}") from exc
    except ImportError as exc:
        raise WorkloadError(
            f"environment {env_id!r} needs a package that is not installed: {exc}"
        ) from exc


def _make_atari(spec: gym.envs.registration.EnvSpec, render_mode: str | None = None) -> gym.Env:
    # the preprocessing does the frame skip (with max-pooling of the last two
    # frames), so the emulator must step one frame at a time
    env = gym.make(spec, frameskip=1, render_mode=render_mode)
    try:
        import cv2  # noqa: F401  (AtariPreprocessing resizes with OpenCV)
    except ImportError as exc:
        env.close()
        raise WorkloadError(
            f"Atari preprocessing needs opencv ({exc}); `pip install opencv-python-headless`"
        ) from exc
    env = gym.wrappers.AtariPreprocessing(
        env, noop_max=ATARI_NOOP_MAX, frame_skip=4, screen_size=ATARI_SCREEN,
        grayscale_obs=True, scale_obs=False)
    return gym.wrappers.FrameStackObservation(LifeLoss(env), ATARI_FRAME_STACK)


class LifeLoss(gym.Wrapper[Any, Any, Any, Any]):
    """Says in `info["life_lost"]` whether the step cost the player a life.

    The game goes on (its score is the whole game's); a workload with
    `terminal_on_life_loss` ends the learner's returns there, as SB3's and
    CleanRL's EpisodicLifeEnv do by ending the episode.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.lives = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.lives = self.unwrapped.ale.lives()  # type: ignore[attr-defined]
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = self.unwrapped.ale.lives()  # type: ignore[attr-defined]
        info["life_lost"] = lives < self.lives
        self.lives = lives
        return obs, reward, terminated, truncated, info


def space_info(env: gym.Env, env_id: str) -> SpaceInfo:
    """Describe the env's spaces, or raise WorkloadError for ones we cannot handle."""
    obs, act = env.observation_space, env.action_space
    image = (isinstance(obs, gym.spaces.Box) and obs.dtype == np.uint8
             and len(obs.shape) in (2, 3))
    if not isinstance(obs, gym.spaces.Box) or not (len(obs.shape) == 1 or image):
        raise WorkloadError(
            f"environment {env_id!r} has observation space {obs}; supported are a flat Box "
            "(the MLP policy) and a uint8 image Box shaped (C, H, W) or (H, W) (the CNN "
            "policy). Wrap the env: gymnasium.wrappers.FlattenObservation for Dict, Tuple "
            "or float images"
        )
    shape = tuple(int(d) for d in obs.shape)
    threshold = env.spec.reward_threshold if env.spec is not None else None
    if isinstance(act, gym.spaces.Discrete):
        return SpaceInfo(shape, True, int(act.n), reward_threshold=threshold, image=image)
    if isinstance(act, gym.spaces.Box) and len(act.shape) == 1:
        return SpaceInfo(
            shape, False, int(act.shape[0]),
            action_low=act.low.astype(np.float32), action_high=act.high.astype(np.float32),
            reward_threshold=threshold, image=image,
        )
    raise WorkloadError(
        f"environment {env_id!r} has action space {act}; supported are Discrete and a "
        "1-D Box (for MultiDiscrete or Tuple actions, wrap the env to one of those)"
    )


def describe(env_id: str) -> SpaceInfo:
    env = make_env(env_id)
    try:
        return space_info(env, env_id)
    finally:
        env.close()


def make_vector_env(env_id: str, num_envs: int) -> gym.vector.SyncVectorEnv:
    """`num_envs` copies stepped in this process; finished episodes reset in
    the same step, with the final observation in `info["final_obs"]`."""
    first = make_env(env_id)
    try:
        space_info(first, env_id)
    except WorkloadError:
        first.close()
        raise
    fns = [lambda: first] + [lambda: make_env(env_id) for _ in range(num_envs - 1)]
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
