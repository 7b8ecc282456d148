"""Policy weights and optimizer state <-> named numpy arrays (for the wire and checkpoints).

Loading checks every array against the model first (names, shapes, dtypes,
finite values) and refuses a mismatch with WireError: the arrays may come
from the wire. Its messages name the model's own parameters, never a name
or value the arrays brought.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from minions.errors import WireError
from minions.workload.flat_adam import AdamLike

_MOMENTS = ("exp_avg", "exp_avg_sq", "step")
_STATE_DTYPE = np.dtype(np.float32)
"""What optimizer_to_arrays writes, and the fused Adam takes."""


def weights_to_arrays(model: nn.Module) -> dict[str, np.ndarray]:
    return {name: t.detach().cpu().numpy().copy() for name, t in model.state_dict().items()}


def _numpy_dtype(dtype: torch.dtype) -> np.dtype:
    return torch.empty(0, dtype=dtype).numpy().dtype


def _examples(names: list[str]) -> str:
    return f" (e.g. {names[0]!r})" if names else ""


def check_weights(model: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Refuse weights that are not exactly the model's: the same names, shapes and
    dtypes, all values finite."""
    expected = model.state_dict()
    missing = [n for n in expected if n not in arrays]
    unexpected = sum(1 for n in arrays if n not in expected)
    wrong = [n for n, t in expected.items() if n in arrays
             and (np.shape(arrays[n]) != tuple(t.shape)
                  or np.asarray(arrays[n]).dtype != _numpy_dtype(t.dtype))]
    if missing or unexpected or wrong:
        raise WireError(
            f"weights do not fit the policy: {len(missing)} missing{_examples(missing)}, "
            f"{unexpected} unexpected, {len(wrong)} of the wrong shape or "
            f"dtype{_examples(wrong)}")
    bad = [n for n in expected if np.issubdtype(arrays[n].dtype, np.floating)
           and not np.isfinite(arrays[n]).all()]
    if bad:
        raise WireError(f"weights hold NaN or inf{_examples(bad)}")


def load_weights(model: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    check_weights(model, arrays)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in arrays.items()})


def optimizer_to_arrays(
    model: nn.Module, optimizer: AdamLike
) -> dict[str, np.ndarray]:
    """Adam's per-parameter moments and step counts, keyed by parameter name."""
    out: dict[str, np.ndarray] = {}
    for name, param in model.named_parameters():
        state = optimizer.state.get(param)
        if not state:
            continue
        for key in _MOMENTS:
            value = state[key]
            tensor = value if isinstance(value, torch.Tensor) else torch.tensor(float(value))
            out[f"{name}/{key}"] = tensor.detach().cpu().numpy().astype(np.float32).copy()
    return out


def check_optimizer(model: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Refuse optimizer state that does not fit the model: every parameter has all of
    Adam's moments or none, each float32 of its parameter's shape (a step: one
    value), finite, with exp_avg_sq and step >= 0."""
    params = dict(model.named_parameters())
    unexpected = 0
    wrong: list[str] = []
    moments: dict[str, set[str]] = {}
    for key, value in arrays.items():
        name, _, moment = key.rpartition("/")
        if name not in params or moment not in _MOMENTS:
            unexpected += 1
            continue
        moments.setdefault(name, set()).add(moment)
        shape_ok = value.size == 1 and value.ndim <= 1 if moment == "step" \
            else value.shape == tuple(params[name].shape)
        if not shape_ok or value.dtype != _STATE_DTYPE:
            wrong.append(f"{name}/{moment}")
    incomplete = [n for n, found in moments.items() if len(found) != len(_MOMENTS)]
    if unexpected or incomplete or wrong:
        raise WireError(
            f"optimizer state does not fit the policy: {unexpected} unexpected, "
            f"{len(incomplete)} parameters without all of {', '.join(_MOMENTS)}"
            f"{_examples(incomplete)}, {len(wrong)} of the wrong shape or "
            f"dtype{_examples(wrong)}")
    if not all(np.isfinite(v).all() for v in arrays.values()):
        raise WireError("optimizer state holds NaN or inf")
    if any((arrays[f"{n}/{m}"] < 0).any() for n in moments for m in ("exp_avg_sq", "step")):
        raise WireError("optimizer state: exp_avg_sq and step must be >= 0")


def load_optimizer(
    model: nn.Module, optimizer: AdamLike, arrays: dict[str, np.ndarray]
) -> None:
    check_optimizer(model, arrays)
    params = dict(model.named_parameters())
    for key, value in arrays.items():
        name, _, moment = key.rpartition("/")
        param = params[name]
        tensor = torch.from_numpy(np.array(value))
        state = optimizer.state[param]
        state[moment] = tensor.reshape(()) if moment == "step" else tensor.reshape(param.shape)
