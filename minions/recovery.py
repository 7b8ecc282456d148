"""What a run needs to survive a killed driver: checkpoints, resume, orphan sweeps.

The driver holds every piece of training state (functions are stateless), so
one checkpoint file per round is enough to continue a run killed at any
point: `minions deploy --resume RUN_DIR`. Rounds replay deterministically
(actor and learner seeds come from the run seed and the round number), so a
resumed run ends in the same state as one that was never killed.

Money survives too. `ledger.jsonl` holds every closed instance and
`ledger-open.jsonl` every launch; on resume, instances the killed driver
left running are found through the backend, terminated and billed, and
launches that were never closed but are gone are billed to the latest time
they could have lived (their maximum lifetime), so the budget left is never
overstated.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from minions import jsonl, rundir
from minions.backend import Backend
from minions.billing import Ledger
from minions.config import WorkloadConfig
from minions.errors import ConfigError, RecoveryError, RunDirectoryError
from minions.protocol import Arrays
from minions.scheduling import RoundState
from minions.workload.normalize import RunningMeanStd

if TYPE_CHECKING:
    import torch

log = logging.getLogger("minions.recovery")

CHECKPOINT_FORMAT = 2
"""Version of checkpoint.pt; a checkpoint of another format is refused."""
CHECKPOINT = "checkpoint.pt"


@dataclass
class TrainingState:
    """Everything that carries from one round to the next, and so into a checkpoint."""

    round: int
    env_steps: int
    weights: Arrays
    optimizer: Arrays
    kl_coef: float
    round_state: RoundState
    obs_rms: RunningMeanStd
    ret_rms: RunningMeanStd
    rewards: list[float] = field(default_factory=list)
    eval_rewards: list[float] = field(default_factory=list)
    """The mean return of each evaluation during training (`eval_every`), in order."""
    scheduler: dict[str, Any] = field(default_factory=dict)
    elapsed: float = 0.0
    """Wall seconds the run had trained before this checkpoint (over all resumes)."""
    env_states: list[Arrays] = field(default_factory=list)
    """The episodes the next round's actors go on from (`continue_episodes`), one
    actor's envs each."""


def _tensors(arrays: Arrays) -> dict[str, torch.Tensor]:
    import torch  # here, not at import: the driver opens its backend before torch loads

    return {n: torch.from_numpy(np.array(a)) for n, a in arrays.items()}


def _arrays(tensors: dict[str, torch.Tensor]) -> Arrays:
    return {n: t.numpy() for n, t in tensors.items()}


def save_checkpoint(run_dir: Path, run_id: str, workload_json: str, s: TrainingState) -> None:
    """Write the checkpoint atomically: a crash or a full disk keeps the last good one."""
    import torch

    atomic_torch_save({
        "format": CHECKPOINT_FORMAT, "run_id": run_id, "round": s.round,
        "env_steps": s.env_steps, "kl_coef": s.kl_coef, "workload": workload_json,
        "weights": _tensors(s.weights), "optimizer": _tensors(s.optimizer),
        "obs_rms": {"mean": torch.from_numpy(s.obs_rms.mean),
                    "var": torch.from_numpy(s.obs_rms.var), "count": s.obs_rms.count},
        "ret_rms": {"mean": float(s.ret_rms.mean), "var": float(s.ret_rms.var),
                    "count": s.ret_rms.count},
        "round_state": asdict(s.round_state), "rewards": list(s.rewards),
        "eval_rewards": list(s.eval_rewards), "scheduler": s.scheduler, "elapsed": s.elapsed,
        "env_states": [_tensors(state) for state in s.env_states],
    }, run_dir / CHECKPOINT)


def read_checkpoint(run_dir: Path, workload_json: str, then: str) -> dict[str, Any] | None:
    """checkpoint.pt's contents (tensors and plain values), once its format and workload
    are checked against the run's; None when the run has none yet. `then` is what the
    caller does with it ("resumed", "loaded"), for the errors."""
    import torch

    path = run_dir / CHECKPOINT
    if not path.exists():
        return None
    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises several types for a corrupt file
        raise RecoveryError(f"{path} cannot be read ({exc}): it is damaged, or not a "
                            f"checkpoint minions wrote; the run cannot be {then}") from exc
    found = data.get("format") if isinstance(data, dict) else None
    if found != CHECKPOINT_FORMAT:
        raise RecoveryError(
            f"{path} is checkpoint format {found!r}, this minions reads format "
            f"{CHECKPOINT_FORMAT}; the run can be {then} with the minions version that "
            "wrote it")
    if not isinstance(data.get("workload"), str) \
            or not _same_workload(data["workload"], workload_json):
        raise RecoveryError(f"{path} was written for another workload than {run_dir}/config.json")
    return data


def load_checkpoint(run_dir: Path, workload_json: str) -> TrainingState | None:
    """The run's last checkpoint, or None when it has none yet; refuses other formats."""
    data = read_checkpoint(run_dir, workload_json, "resumed")
    if data is None:
        return None
    obs_rms = RunningMeanStd(tuple(data["obs_rms"]["mean"].shape))
    obs_rms.mean = data["obs_rms"]["mean"].numpy()
    obs_rms.var = data["obs_rms"]["var"].numpy()
    obs_rms.count = float(data["obs_rms"]["count"])
    ret_rms = RunningMeanStd(())
    ret_rms.mean = np.asarray(data["ret_rms"]["mean"], np.float64)
    ret_rms.var = np.asarray(data["ret_rms"]["var"], np.float64)
    ret_rms.count = float(data["ret_rms"]["count"])
    return TrainingState(
        round=int(data["round"]), env_steps=int(data["env_steps"]),
        weights=_arrays(data["weights"]), optimizer=_arrays(data["optimizer"]),
        kl_coef=float(data["kl_coef"]), round_state=RoundState(**data["round_state"]),
        obs_rms=obs_rms, ret_rms=ret_rms, rewards=[float(r) for r in data["rewards"]],
        eval_rewards=[float(r) for r in data.get("eval_rewards", [])],  # older ones: none
        scheduler=dict(data["scheduler"]), elapsed=float(data["elapsed"]),
        env_states=[_arrays(state) for state in data.get("env_states", [])],  # older: none
    )


def _same_workload(saved: str, current: str) -> bool:
    """The same WorkloadConfig, a field added since the checkpoint taking its default."""
    if saved == current:
        return True
    try:
        return WorkloadConfig.from_json(saved) == WorkloadConfig.from_json(current)
    except ConfigError:
        return False


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save to a temporary file, then rename over `path`.

    A failure (ENOSPC, EACCES, ...) removes the temporary file, leaves the
    previous file untouched and raises RunDirectoryError saying so.
    """
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)  # serialised in memory: a failed write is a plain OSError
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with rundir.open_private(tmp, "wb") as fh:
            fh.write(buffer.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        kept = f"the last good {path.name} is intact" if path.exists() else "no earlier file"
        raise RunDirectoryError(
            f"could not write {path}: {os.strerror(exc.errno or errno.EIO)}; {kept}. Free space "
            f"or fix permissions, then continue with `minions deploy --resume {path.parent}`"
        ) from exc


def truncate_metrics(path: Path, last_round: int) -> None:
    """Drop metric lines of rounds after the checkpoint: they will be run again."""
    if not path.exists():
        return
    kept = [r for r in jsonl.read(path) if r["round"] <= last_round]
    rundir.write_private(path, "".join(json.dumps(r) + "\n" for r in kept))


def sweep_orphans(backend: Backend, ledger: Ledger, run_id: str) -> int:
    """gc on start: stop what this run left running (billing it) and any
    instance of any run past its expiry. Returns how many were removed."""
    now = time.time()
    mine, expired = [], []
    for handle in backend.find(None):
        if handle.run_id == run_id:
            mine.append(handle)
        elif handle.expires_at is not None and handle.expires_at < now:
            expired.append(handle)
    for handle in mine:
        if handle.instance_id not in ledger.lives:
            ledger.opened(handle)
    if mine or expired:
        log.warning("removing %d leftover instance(s) of this run and %d expired one(s)",
                    len(mine), len(expired))
        backend.stop(mine + expired)
    for handle in mine:
        ledger.closed(handle.instance_id)
    return len(mine) + len(expired)
