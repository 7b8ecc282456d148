"""Continue episodes across rounds: each env's exact state as named arrays.

An actor's call is stateless (its result depends only on its request), so an
episode still running when a round ends can go on in the next round only if
its state travels. With `continue_episodes` on, an actor returns its envs'
states beside the rollout, the driver keeps them (in its checkpoint too) and
hands them to an actor of the next round, which restores them into its own
envs. Without it every round starts new episodes: the policy never sees a
state later than the round's length (an Atari game past step 512), and the
training return counts only the episodes short enough to end inside one round.

A state is a few arrays per env, named `<env index>/<part>`: the observation
the next step acts on, the episode's running return and length, and a part per
layer of the env's wrapper chain that holds state. Known layers:

  - gymnasium's TimeLimit (the steps taken), AtariPreprocessing (the two
    max-pooled screens; lives are read back from the emulator, as minions'
    own LifeLoss reads them) and
    FrameStackObservation (outermost only: its queue is rebuilt from the
    observation); OrderEnforcing and PassiveEnvChecker hold none;
  - as the innermost env: ale-py's games (the emulator, `ALEState.serialize`),
    MuJoCo envs (`mj_getState` with mjSTATE_INTEGRATION: everything mj_step
    reads), gymnasium's classic-control envs (their `state`), and any env of
    the user's that defines `minions_state() -> dict[str, ndarray]` and
    `minions_restore(state)`.

An env with any other layer cannot be carried (`unsupported` names the layer):
its episodes restart every round, as without the option. Restoring is exact:
the restored env, stepped with the same actions, gives the same observations
and rewards (tests/test_carry.py). A restore follows the call's seeded reset,
so the episodes that start later in the call draw from the call's seed, and a
call's result still depends only on its request.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from minions.errors import WireError
from minions.protocol import Arrays
from minions.workload.envs import LifeLoss

log = logging.getLogger("minions.carry")

VARIABLE_SIZE = ("ale.state",)
"""Parts whose length varies between states (checked for kind, not for shape)."""
MAX_VARIABLE_BYTES = 1 << 20
"""The longest variable-size part accepted (an ALE state is about 8 kB)."""


@dataclass(frozen=True)
class _Layer:
    """How one kind of wrapper or env holds its state."""

    name: str
    matches: Callable[[Any], bool]
    save: Callable[[Any], Arrays]
    load: Callable[[Any, Mapping[str, np.ndarray]], None]


def _module_is(prefix: str) -> Callable[[Any], bool]:
    return lambda obj: type(obj).__module__.startswith(prefix)


def _stateless(*classes: type) -> _Layer:
    return _Layer(classes[0].__name__, lambda obj: type(obj) in classes,
                  lambda obj: {}, lambda obj, parts: None)


def _save_time_limit(layer: Any) -> Arrays:
    return {"elapsed": np.array(layer._elapsed_steps, np.int64)}


def _load_time_limit(layer: Any, parts: Mapping[str, np.ndarray]) -> None:
    elapsed = int(parts["elapsed"])
    if not 0 <= elapsed < layer._max_episode_steps:
        raise WireError(f"env_state time_limit.elapsed is outside "
                        f"0..{layer._max_episode_steps - 1} (the env's max_episode_steps)")
    layer._elapsed_steps = elapsed


def _save_preprocessing(layer: Any) -> Arrays:
    return {"screens": np.array(layer.obs_buffer)}


def _load_preprocessing(layer: Any, parts: Mapping[str, np.ndarray]) -> None:
    for i, screen in enumerate(parts["screens"]):
        layer.obs_buffer[i][...] = screen
    layer.lives, layer.game_over = layer.ale.lives(), False


def _save_ale(env: Any) -> Arrays:
    return {"state": np.frombuffer(env.ale.cloneState().serialize(), np.uint8).copy()}


def _load_ale(env: Any, parts: Mapping[str, np.ndarray]) -> None:
    import ale_py

    try:
        state = ale_py.ALEState(parts["state"].tobytes())
    except Exception:  # ale-py's bindings raise SystemError for bytes it cannot read
        raise WireError("env_state ale.state is not an emulator state this ale-py "
                        "can read") from None
    env.ale.restoreState(state)


def _is_mujoco(env: Any) -> bool:
    return any(c.__name__ == "MujocoEnv" and c.__module__.startswith("gymnasium.envs.mujoco")
               for c in type(env).__mro__)


def _mujoco_spec() -> int:
    import mujoco

    return int(mujoco.mjtState.mjSTATE_INTEGRATION)


def _save_mujoco(env: Any) -> Arrays:
    import mujoco

    spec = _mujoco_spec()
    state = np.empty(mujoco.mj_stateSize(env.model, spec), np.float64)
    mujoco.mj_getState(env.model, env.data, state, spec)
    return {"state": state}


def _load_mujoco(env: Any, parts: Mapping[str, np.ndarray]) -> None:
    import mujoco

    _finite("mujoco.state", parts["state"])
    mujoco.mj_setState(env.model, env.data, parts["state"], _mujoco_spec())
    mujoco.mj_forward(env.model, env.data)


def _save_classic(env: Any) -> Arrays:
    return {"state": np.asarray(env.state, np.float64).copy()}


def _load_classic(env: Any, parts: Mapping[str, np.ndarray]) -> None:
    _finite("classic.state", parts["state"])
    env.state = parts["state"].copy()


def _is_users(env: Any) -> bool:
    return callable(getattr(env, "minions_state", None)) \
        and callable(getattr(env, "minions_restore", None))


def _save_users(env: Any) -> Arrays:
    state = env.minions_state()
    if not isinstance(state, Mapping) or not all(
            isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()):
        raise TypeError(f"{type(env).__name__}.minions_state() must return a dict of "
                        "str -> numpy array")
    return dict(state)


def _load_users(env: Any, parts: Mapping[str, np.ndarray]) -> None:
    try:
        env.minions_restore(dict(parts))
    except Exception as exc:  # its words may hold the request's values: logged, not sent
        log.warning("%s.minions_restore refused a state: %r", type(env).__name__, exc)
        raise WireError(f"env_state: {type(env).__name__}.minions_restore refused it "
                        f"({type(exc).__name__}; the function's log has its message)") from None


def _finite(name: str, array: np.ndarray) -> None:
    if not np.isfinite(array).all():
        raise WireError(f"env_state {name} holds NaN or inf")


WRAPPERS = (
    _Layer("time_limit", lambda w: isinstance(w, gym.wrappers.TimeLimit),
           _save_time_limit, _load_time_limit),
    _Layer("preprocessing", lambda w: isinstance(w, gym.wrappers.AtariPreprocessing),
           _save_preprocessing, _load_preprocessing),
    _Layer("life_loss", lambda w: isinstance(w, LifeLoss),
           lambda w: {}, lambda w, parts: setattr(w, "lives", w.unwrapped.ale.lives())),
    # rebuilt from the observation (restore_frames): nothing of its own
    _stateless(gym.wrappers.FrameStackObservation),
    _stateless(gym.wrappers.OrderEnforcing),
    _stateless(gym.wrappers.PassiveEnvChecker),
)
ENVS = (
    _Layer("user", _is_users, _save_users, _load_users),
    _Layer("ale", lambda env: _module_is("ale_py")(env) and hasattr(env, "ale"),
           _save_ale, _load_ale),
    _Layer("mujoco", _is_mujoco, _save_mujoco, _load_mujoco),
    _Layer("classic", lambda env: _module_is("gymnasium.envs.classic_control")(env)
           and hasattr(env, "state"), _save_classic, _load_classic),
)


def _chain(env: gym.Env) -> list[tuple[_Layer | None, Any]]:
    """Each layer from the outermost wrapper in, with its handler (None if unknown)."""
    out: list[tuple[_Layer | None, Any]] = []
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        out.append((next((h for h in WRAPPERS if h.matches(layer)), None), layer))
        layer = layer.env
    out.append((next((h for h in ENVS if h.matches(layer)), None), layer))
    return out


def unsupported(env: gym.Env) -> str | None:
    """The first layer of `env` whose state cannot be carried, or None when all can."""
    for depth, (handler, layer) in enumerate(_chain(env)):
        if handler is None:
            return type(layer).__name__
        if depth and isinstance(layer, gym.wrappers.FrameStackObservation):
            return f"{type(layer).__name__} (carried only as the outermost wrapper)"
    return None


def _save_env(env: gym.Env) -> Arrays:
    parts: Arrays = {}
    for handler, layer in _chain(env):
        assert handler is not None
        parts.update({f"{handler.name}.{k}": v for k, v in handler.save(layer).items()})
    return parts


def _env_parts(env: gym.Env, obs: np.ndarray, episode_return: float,
               episode_length: int) -> Arrays:
    """One env's state: the episode's observation, return and length, then its layers'."""
    return {"obs": np.array(obs), "return": np.array(episode_return, np.float64),
            "length": np.array(episode_length, np.int64), **_save_env(env)}


def snapshot(envs: gym.vector.SyncVectorEnv, obs: np.ndarray, returns: np.ndarray,
             lengths: np.ndarray) -> Arrays:
    """The state of every env of `envs`, whose last observations are `obs` and whose
    running episodes have made `returns` over `lengths` steps; empty when the envs
    cannot be carried."""
    if unsupported(envs.envs[0]) is not None:
        return {}
    state: Arrays = {}
    for i, env in enumerate(envs.envs):
        parts = _env_parts(env, obs[i], returns[i], lengths[i])
        state.update({f"{i}/{k}": v for k, v in parts.items()})
    return state


def restore(envs: gym.vector.SyncVectorEnv, obs: np.ndarray, state: Mapping[str, np.ndarray]
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Put `state` (a `snapshot`) into `envs`, just reset, whose reset observations are
    `obs`. Returns the observations, running returns and lengths to go on from.
    Raises WireError naming what does not fit these envs."""
    why = unsupported(envs.envs[0])
    if why is not None:
        raise WireError(f"env_state was sent, but this env cannot be carried (its layer {why} "
                        "is not one minions.workload.carry knows)")
    n = len(envs.envs)
    by_env: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
    for name, array in state.items():
        index, _, part = name.partition("/")
        if not (index.isdigit() and int(index) < n and part):
            raise WireError(f"env_state holds an array not named <env 0..{n - 1}>/<part> "
                            f"(the call has {n} envs)")
        by_env[int(index)][part] = array
    obs = np.array(obs)
    returns, lengths = np.zeros(n, np.float64), np.zeros(n, np.int64)
    for i, env in enumerate(envs.envs):
        parts = by_env[i]
        _check_parts(i, parts, _env_parts(env, obs[i], returns[i], lengths[i]))
        for handler, layer in reversed(_chain(env)):  # the env first: wrappers read it
            assert handler is not None
            prefix = f"{handler.name}."
            handler.load(layer, {k[len(prefix):]: v for k, v in parts.items()
                                 if k.startswith(prefix)})
        obs[i] = parts["obs"]
        _restore_frames(env, parts["obs"])
        returns[i], lengths[i] = float(parts["return"]), int(parts["length"])
        if lengths[i] < 0 or not np.isfinite(returns[i]):
            raise WireError(f"env_state {i}/length must be >= 0 and {i}/return finite")
    return obs, returns, lengths


def _check_parts(i: int, parts: Mapping[str, np.ndarray], own: Mapping[str, Any]) -> None:
    """Refuse parts that differ from this env's own snapshot in name, kind or shape."""
    missing, extra = sorted(set(own) - set(parts)), len(set(parts) - set(own))
    if missing or extra:
        raise WireError(f"env_state of env {i} lacks {missing} and has {extra} parts this "
                        f"env does not have ({sorted(own)}): it was taken from another env")
    for name, mine in own.items():
        mine, theirs = np.asarray(mine), parts[name]
        if theirs.dtype != mine.dtype:
            raise WireError(f"env_state {i}/{name} is not {mine.dtype} (this env's)")
        if name in VARIABLE_SIZE:
            if theirs.ndim != 1 or theirs.nbytes > MAX_VARIABLE_BYTES:
                raise WireError(f"env_state {i}/{name} must be 1-D and at most "
                                f"{MAX_VARIABLE_BYTES} bytes")
        elif theirs.shape != mine.shape:
            raise WireError(f"env_state {i}/{name} is not shaped {mine.shape} (this env's)")


def _restore_frames(env: gym.Env, obs: np.ndarray) -> None:
    """A FrameStackObservation's queue is the stacked observation's frames."""
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.FrameStackObservation):
            layer.obs_queue = collections.deque(list(np.array(obs)), maxlen=layer.stack_size)
            return
        layer = layer.env
