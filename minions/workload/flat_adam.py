"""Adam and gradient-norm clipping over one flat buffer of a model's parameters.

A PPO update of a small MLP is hundreds of minibatch steps of a few
thousand values each, where `torch.optim.Adam.step` and
`torch.nn.utils.clip_grad_norm_` cost more in Python than in arithmetic
(they loop over and group the parameters at every call):
`bench/learner.py optimizer` times one clip + step both ways.

`FlatAdam` puts the parameters, their gradients and Adam's moments into
one buffer each for the length of an update: the parameters and their
`.grad` become views of it (autograd accumulates into the views), the
clip is one norm, and a step is one call of the functional
`torch.optim.adam.adam` (fused). The arithmetic is torch's own, so an
update is the one `Adam` + `clip_grad_norm_` would make, to float
rounding. Between updates the moments are kept per parameter (what travels
and is checkpointed, minions.workload.state): `FlatAdam` reads them at the
start and writes them back in `close`.

Their holder is `AdamState`, not `torch.optim.Adam`: the first
`torch.optim.Adam` a process builds imports `torch._dynamo`, 1.4 to 1.6 s of
CPU on a 2-core machine (measured 2026-12-21; torch's own import is about
1.5 s), which every learner's cold start and the local fork server's
template paid for an object whose `step` is never called. The functional
`adam` imports nothing more. `FlatAdam` takes either holder.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import torch
from torch import nn
from torch.optim.adam import adam


class AdamState:
    """Adam's settings and per-parameter moments, shaped as `torch.optim.Adam` keeps
    them (`param_groups`, and `state[param]` with `step`, `exp_avg`, `exp_avg_sq`),
    without its `step`: updates step through `FlatAdam`."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float, eps: float = 1e-5,
                 betas: tuple[float, float] = (0.9, 0.999)) -> None:
        self.param_groups: list[dict[str, Any]] = [{
            "params": list(params), "lr": lr, "betas": betas, "eps": eps,
            "weight_decay": 0.0, "amsgrad": False, "maximize": False}]
        # a defaultdict, as torch's: loading writes state[param][moment] into it
        self.state: defaultdict[torch.Tensor, dict[str, torch.Tensor]] = defaultdict(dict)


AdamLike = AdamState | torch.optim.Adam
"""What holds an update's Adam state: ours, or torch's own (tests step it as a reference)."""


class FlatAdam:
    """One update's Adam over a flat copy of `model`'s parameters (see the module doc).

    Use as a context manager, or call `close` when the update ends: until then
    the model's parameters live in the flat buffer.
    """

    def __init__(self, model: nn.Module, optimizer: AdamLike) -> None:
        if len(optimizer.param_groups) != 1:
            raise ValueError("FlatAdam takes an Adam of one parameter group")
        group = optimizer.param_groups[0]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("FlatAdam runs plain Adam (no weight decay, amsgrad or maximize)")
        self._optimizer = optimizer
        self._beta1, self._beta2 = group["betas"]
        self._eps = float(group["eps"])
        self._lr = float(group["lr"])
        state = optimizer.state
        params = [p for p in model.parameters() if p.requires_grad]
        # Adam keeps a step count per parameter; parameters of one count share a slice
        # (normally all of them: they are stepped together), so each count is one entry
        params.sort(key=lambda p: float(state[p]["step"]) if state.get(p) else 0.0)
        total = sum(p.numel() for p in params)
        first = params[0] if params else torch.empty(0)  # the buffers take its dtype, device
        self._flat = first.new_empty(total)
        self.grad = first.new_zeros(total)
        self._exp_avg = first.new_zeros(total)
        self._exp_avg_sq = first.new_zeros(total)
        self._slices: list[tuple[nn.Parameter, slice, torch.Tensor]] = []
        bounds: dict[float, list[int]] = {}  # step count -> [start, end)
        steps: dict[float, torch.Tensor] = {}  # step count -> its tensor, shared by its slice
        start = 0
        for p in params:
            span = slice(start, start + p.numel())
            self._flat[span] = p.detach().reshape(-1)
            moments = state.get(p)
            step = float(moments["step"]) if moments else 0.0
            if moments:
                self._exp_avg[span] = moments["exp_avg"].reshape(-1)
                self._exp_avg_sq[span] = moments["exp_avg_sq"].reshape(-1)
            p.data = self._flat[span].view_as(p)
            p.grad = self.grad[span].view_as(p)
            self._slices.append((p, span, steps.setdefault(step, torch.tensor(step))))
            bounds.setdefault(step, [start, start])[1] = span.stop
            start = span.stop
        self._entries = [(slice(lo, hi), steps[step]) for step, (lo, hi) in bounds.items()]

    def zero_grad(self) -> None:
        self.grad.zero_()

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """torch.nn.utils.clip_grad_norm_'s rule (2-norm over all gradients) on the
        buffer; returns the norm before clipping."""
        norm = torch.linalg.vector_norm(self.grad)
        self.grad.mul_((max_norm / (norm + 1e-6)).clamp_(max=1.0))
        return norm

    def step(self) -> None:
        spans = [span for span, _ in self._entries]
        adam([self._flat[s] for s in spans], [self.grad[s] for s in spans],
             [self._exp_avg[s] for s in spans], [self._exp_avg_sq[s] for s in spans], [],
             [step for _, step in self._entries], fused=True, amsgrad=False,
             beta1=self._beta1, beta2=self._beta2, lr=self._lr, weight_decay=0.0,
             eps=self._eps, maximize=False)

    def close(self) -> None:
        """Write the moments back to the per-parameter Adam and give every parameter its
        own storage again (its `.grad` is cleared)."""
        state = self._optimizer.state
        for p, span, step in self._slices:
            state[p] = {"step": step.clone(),
                        "exp_avg": self._exp_avg[span].view_as(p).clone(),
                        "exp_avg_sq": self._exp_avg_sq[span].view_as(p).clone()}
            p.data = p.data.clone()
            p.grad = None

    def __enter__(self) -> FlatAdam:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
