"""A run's deterministic policy as a self-contained file (`minions export`).

The exported module maps a batch of raw observations (float32 vectors, or
Atari's uint8 frame stacks) to a batch of actions: the observation
normalisation of the run (its statistics are constants of the file), the
policy network, then the argmax of the logits (Discrete: int64 actions) or
the mean clipped to the action bounds (Box: float32 actions). Nothing of
minions is needed to use it: torch.jit.load for TorchScript, any ONNX
runtime for ONNX.

An ONNX file is checked before it is reported written: onnxruntime's
actions on a batch of real observations from the env must be the PyTorch
policy's (ExportMismatchError otherwise, and the file is removed).
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import os
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from minions.errors import MinionsError
from minions.inference import Policy, one_thread
from minions.workload.envs import make_env
from minions.workload.policy import OBS_CLIP

FORMATS = ("torchscript", "onnx")
INPUT_NAME = "obs"
OUTPUT_NAME = "action"
ONNX_OPSET = 18
CHECK_OBSERVATIONS = 256
"""Real observations the ONNX file is checked on (from stochastic episodes)."""
CHECK_RTOL, CHECK_ATOL = 1e-4, 1e-5
"""How close onnxruntime's Box actions (and, for Discrete, the logits of its
choice and of PyTorch's, which a near-tie may swap) must be to PyTorch's."""

Step = Callable[[str], None]
"""Called with the name of each long step as it starts (a progress display)."""


class ExportError(MinionsError):
    """A policy cannot be exported (unknown format, unwritable file, exporter failure)."""


class ExportMismatchError(ExportError):
    """The exported file does not act as the PyTorch policy does."""


class DeterministicPolicy(nn.Module):
    """obs batch -> action batch: normalisation, the policy network, argmax or clip.

    Holds only what acting needs (no critic), as copies: the policy it was
    made from is not changed by exporting."""

    obs_mean: torch.Tensor
    obs_var: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        model = policy.model
        self.discrete = policy.space.discrete
        self.normalize_obs = bool(model.normalize_obs)
        self.actor = copy.deepcopy(model.policy_network()).eval()
        self.register_buffer("obs_mean", model.obs_mean.detach().clone())
        self.register_buffer("obs_var", model.obs_var.detach().clone())
        space = policy.space
        self.clip = not self.discrete and space.action_low is not None \
            and space.action_high is not None
        low = space.action_low if self.clip else np.zeros(0, np.float32)
        high = space.action_high if self.clip else np.zeros(0, np.float32)
        self.register_buffer("low", torch.as_tensor(np.asarray(low, np.float32)))
        self.register_buffer("high", torch.as_tensor(np.asarray(high, np.float32)))
        self.requires_grad_(False)  # an inference module: its outputs need no graph

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs
        if self.normalize_obs:  # as ActorCritic.features
            x = ((x - self.obs_mean) * torch.rsqrt(self.obs_var + 1e-8)).clamp(-OBS_CLIP,
                                                                                OBS_CLIP)
        params = self.actor(x)
        if self.discrete:
            return params.argmax(-1)
        if self.clip:
            return torch.maximum(torch.minimum(params, self.high), self.low)
        return params


@dataclass
class Exported:
    """Where an export went and what the file takes and gives."""

    path: Path
    format: str
    input_name: str
    input_shape: tuple[str | int, ...]
    input_dtype: str
    output_name: str
    output_shape: tuple[str | int, ...]
    output_dtype: str
    checked_on: int = 0
    """Real observations the file was checked on (ONNX), 0 when not checked."""

    def describe(self) -> str:
        def shape(s: tuple[str | int, ...]) -> str:
            return f"({', '.join(map(str, s))})"
        checked = f"; checked against PyTorch on {self.checked_on} env observations" \
            if self.checked_on else ""
        return (f"{self.format} policy written to {self.path} ({self.path.stat().st_size:,} "
                f"bytes): input {self.input_name!r} {self.input_dtype}{shape(self.input_shape)}"
                f" -> output {self.output_name!r} {self.output_dtype}"
                f"{shape(self.output_shape)}{checked}")


def _signature(policy: Policy, fmt: str, path: Path, checked: int) -> Exported:
    space = policy.space
    discrete = space.discrete
    return Exported(
        path=path, format=fmt, input_name=INPUT_NAME, input_shape=("batch", *space.obs_shape),
        input_dtype="uint8" if space.image else "float32", output_name=OUTPUT_NAME,
        output_shape=("batch",) if discrete else ("batch", space.action_dim),
        output_dtype="int64" if discrete else "float32", checked_on=checked)


def export(policy: Policy, fmt: str, out: str | os.PathLike[str],
           step: Step | None = None, check_observations: int = CHECK_OBSERVATIONS) -> Exported:
    """Write `policy` as a deterministic `fmt` module ("torchscript" or "onnx") to `out`.

    An ONNX file is checked with onnxruntime on `check_observations` observations
    from the policy's env (0: no check) and removed if it disagrees."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    path = Path(out)
    if path.is_dir():
        raise ExportError(f"{path} is a folder; give the file to write, e.g. {path / 'policy'}"
                          f"{'.pt' if fmt == 'torchscript' else '.onnx'}")
    if not path.parent.is_dir():
        raise ExportError(f"cannot write {path}: folder {path.parent} does not exist")
    step = step or (lambda _name: None)
    module = DeterministicPolicy(policy).eval()
    example = torch.from_numpy(_example_batch(policy))
    tmp = path.with_name(path.name + ".tmp")
    try:
        if fmt == "torchscript":
            step("tracing the policy (TorchScript)")
            _write_torchscript(module, example, tmp)
            checked = 0
        else:
            step("exporting the policy (ONNX, torch.export)")
            _write_onnx(module, example, tmp)
            checked = 0
            if check_observations > 0:
                step(f"checking the ONNX file with onnxruntime on {check_observations} "
                     "env observations")
                obs = env_observations(policy, check_observations)
                check_onnx(tmp, policy, obs)
                checked = len(obs)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    return _signature(policy, fmt, path, checked)


def _example_batch(policy: Policy, n: int = 2) -> np.ndarray:
    """A batch shaped like real observations (two, so the batch axis is not taken for
    a constant 1)."""
    space = policy.space
    if space.image:
        return np.random.default_rng(0).integers(0, 256, (n, *space.obs_shape), np.uint8)
    return np.random.default_rng(0).standard_normal((n, *space.obs_shape), np.float32)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Hide what the exporters print about themselves (progress lines, deprecations,
    torchvision's operators it skips): the command says what it does."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._export",
                                              "torch.fx", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _write_torchscript(module: DeterministicPolicy, example: torch.Tensor, path: Path) -> None:
    try:
        with _quiet(), torch.inference_mode(False), torch.no_grad():
            traced = torch.jit.trace(module, (example,), check_trace=True)
            traced.save(str(path))
    except OSError as exc:
        raise ExportError(f"cannot write {path.with_suffix('')}: {exc.strerror}") from exc
    except Exception as exc:  # the tracer raises many kinds
        raise ExportError(f"TorchScript tracing failed: {type(exc).__name__}: {exc}") from exc


def _write_onnx(module: DeterministicPolicy, example: torch.Tensor, path: Path) -> None:
    """torch.export-based ONNX (torch's default exporter since 2.9; the TorchScript one is
    deprecated), weights inside the file, the batch axis dynamic."""
    try:
        import onnxscript  # noqa: F401  (the exporter translates with it)
    except ImportError as exc:
        raise ExportError(f"ONNX export needs onnxscript and onnx ({exc}); "
                          "`pip install onnx onnxscript onnxruntime`") from exc
    batch = torch.export.Dim("batch", min=1)
    try:
        with _quiet(), torch.no_grad():
            program = torch.onnx.export(
                module, (example,), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                opset_version=ONNX_OPSET, dynamo=True, external_data=False,
                dynamic_shapes={"obs": {0: batch}}, verbose=False)
            assert program is not None
            program.save(str(path), external_data=False)
    except OSError as exc:
        raise ExportError(f"cannot write {path}: {exc.strerror}") from exc
    except Exception as exc:  # the exporter raises many kinds
        raise ExportError(f"ONNX export failed: {type(exc).__name__}: {exc}") from exc


def env_observations(policy: Policy, n: int, seed: int = 0) -> np.ndarray:
    """`n` real observations of the policy's env, from episodes played with stochastic
    actions (so they go where the policy goes, and beyond)."""
    env = make_env(policy.env_id)
    rng = np.random.default_rng(seed)
    found: list[np.ndarray] = []
    with contextlib.closing(env), one_thread(not policy.space.image):
        episode = 0
        obs, _ = env.reset(seed=seed)
        while len(found) < n:
            found.append(np.asarray(obs, policy.space.obs_dtype))
            obs, _, terminated, truncated, _ = env.step(
                policy.act(obs, deterministic=False, seed=rng))
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
    return np.stack(found)


def check_onnx(path: Path, policy: Policy, obs: np.ndarray) -> None:
    """Raise ExportMismatchError unless onnxruntime's actions for `obs` are the PyTorch
    policy's (Box: within CHECK_RTOL/ATOL; Discrete: the same action, or one whose
    logit ties PyTorch's choice within the tolerance)."""
    try:
        import onnxruntime
    except ImportError as exc:
        raise ExportError(f"checking the ONNX file needs onnxruntime ({exc}); "
                          "`pip install onnxruntime`") from exc
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    theirs = session.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
    mismatch = action_mismatch(policy, obs, np.asarray(theirs))
    if mismatch:
        raise ExportMismatchError(
            f"the ONNX file does not act as the PyTorch policy: {mismatch}; it was not kept. "
            "Report this with the run folder (torch and onnxruntime versions: "
            f"{torch.__version__}, {onnxruntime.__version__})")


def action_mismatch(policy: Policy, obs: np.ndarray, actions: np.ndarray) -> str | None:
    """Why `actions` are not the policy's deterministic actions for the batch `obs`
    (None when they are; see check_onnx for the tolerance)."""
    ours = policy.act(obs)
    if actions.shape != ours.shape:
        return f"actions shaped {actions.shape}, expected {ours.shape}"
    if policy.space.discrete:
        if not np.issubdtype(actions.dtype, np.integer) or actions.min(initial=0) < 0 \
                or actions.max(initial=0) >= policy.space.action_dim:
            return f"actions {actions.dtype} outside 0..{policy.space.action_dim - 1}"
        params = policy.params(obs)
        rows = np.arange(len(obs))
        chosen = params[rows, actions.astype(np.int64)]
        best = params[rows, ours]
        tie = np.isclose(chosen, best, rtol=CHECK_RTOL, atol=CHECK_ATOL)
        bad = np.flatnonzero(~tie)
        if bad.size:
            return (f"{bad.size} of {len(obs)} actions differ (e.g. observation {bad[0]}: "
                    f"{actions[bad[0]]} instead of {ours[bad[0]]})")
        return None
    if not np.allclose(actions, ours, rtol=CHECK_RTOL, atol=CHECK_ATOL):
        worst = float(np.max(np.abs(actions - ours)))
        return f"actions differ by up to {worst:.3g} (tolerance {CHECK_ATOL} + {CHECK_RTOL} x)"
    return None
