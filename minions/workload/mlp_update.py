"""PPO's minibatch steps for an MLP actor-critic, in numpy, with the gradients written out.

Why not torch autograd here: a minibatch step of a small MLP costs torch its
dispatch and autograd bookkeeping (about 100 ops of a few microseconds each),
not its arithmetic. Hopper's two 2 x 64 tanh nets took 0.82 ms a step through
torch and 0.31 ms this way, whole-update preparation included (an update of
320 steps); `bench/learner.py numpy` times both. The
update is the same as `minions.workload.ppo.TorchMinibatches`': the same
loss term by term, so the same gradients to float32 rounding
(tests/test_mlp_update.py checks them against torch autograd), then torch's
own clip and fused Adam step on `FlatAdam`'s buffers. The parameters and
their gradients are numpy views of those buffers, so the model and the
optimizer stay the update's state exactly as on the torch path.

The derivatives, per minibatch of n samples (adv the normalised advantages,
r the probability ratio, c the clip coefficient):
  policy loss mean(max(-adv r, -adv clip(r, 1-c, 1+c)))
      d/dr = -adv / n where the unclipped term is the larger or r is inside
      the clip range (torch.maximum splits a tie, whose two halves add up the
      same), else 0; and d/dlogp = r d/dr.
  Gaussian logp = -1/2 sum(z^2 + log 2pi) - sum(log_std), z = (a - mu) / std:
      d/dmu = z / std, d/dlog_std = z^2 - 1; entropy's d/dlog_std is 1.
  softmax logp = log_softmax(l)[a]: d/dl = onehot(a) - p; entropy
      H = -sum p log p: d/dl = -p (log p + H).
  KL(old || new), the penalty: Gaussian d/dmu = (mu - mu_old) / var, d/dlog_std =
      1 - (var_old + (mu_old - mu)^2) / var; softmax d/dl = p sum(p_old) - p_old.
  value loss vf_coef/2 mean((v - R)^2): d/dv = vf_coef (v - R) / n.
  A layer y = x W^T + b (then tanh, t' = 1 - t^2): dW = dy^T x, db = sum(dy),
  dx = dy W.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from minions.config import WorkloadConfig
from minions.workload.flat_adam import FlatAdam
from minions.workload.policy import LOG_2PI, ActorCritic
from minions.workload.rollout import log_softmax

_Layer = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""(weight, bias, weight's gradient, bias's gradient): views of FlatAdam's buffers."""


def _layers(net: nn.Module) -> list[_Layer]:
    layers = []
    for module in net.children():
        if isinstance(module, nn.Linear):
            assert module.bias is not None and module.weight.grad is not None \
                and module.bias.grad is not None
            layers.append((module.weight.detach().numpy(), module.bias.detach().numpy(),
                           module.weight.grad.numpy(), module.bias.grad.numpy()))
        elif not isinstance(module, nn.Tanh):
            raise TypeError(f"MlpMinibatches takes Linear and Tanh layers, not {module}")
    return layers


def _forward(layers: list[_Layer], x: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """(each layer's input, the output): tanh between the layers, none after the last."""
    inputs = []
    for i, (weight, bias, _, _) in enumerate(layers):
        inputs.append(x)
        x = x @ weight.T + bias
        if i < len(layers) - 1:
            x = np.tanh(x)
    return inputs, x


def _backward(layers: list[_Layer], inputs: list[np.ndarray], grad: np.ndarray) -> None:
    """Write each layer's gradients, given the loss's gradient at the net's output."""
    for i in range(len(layers) - 1, -1, -1):
        weight, _, grad_weight, grad_bias = layers[i]
        np.matmul(grad.T, inputs[i], out=grad_weight)
        np.sum(grad, axis=0, out=grad_bias)
        if i:
            hidden = inputs[i]  # a tanh output
            grad = (grad @ weight) * (1.0 - hidden * hidden)


class MlpMinibatches:
    """ppo_update's minibatch steps for a vector-observation ActorCritic (see the module doc).

    Built inside the update's FlatAdam; `epoch` gives each epoch's shuffled
    samples, `step` takes one minibatch step, `last` reports the last step.
    """

    def __init__(self, model: ActorCritic, flat: FlatAdam, obs: torch.Tensor,
                 cfg: WorkloadConfig, kl_coef: float, old_log_std: torch.Tensor | None) -> None:
        if model.image:
            raise TypeError("MlpMinibatches takes MLP policies; a CNN's update is torch's")
        self._flat, self._cfg, self._kl_coef = flat, cfg, kl_coef
        self._discrete = model.discrete
        with torch.no_grad():  # the statistics are fixed for the update: normalise once
            self._features = model.features(obs).numpy()
        self._actor, self._critic = _layers(model.actor), _layers(model.critic)
        written = sum(a.size + b.size for _, _, a, b in self._actor + self._critic)
        if not model.discrete:
            assert model.log_std.grad is not None and old_log_std is not None
            self._log_std = model.log_std.detach().numpy()
            self._grad_log_std = model.log_std.grad.numpy()
            self._old_log_std = old_log_std.numpy()
            self._old_var = np.exp(2 * self._old_log_std)
            written += self._log_std.size
        if written != flat.grad.numel():
            raise TypeError("MlpMinibatches writes the gradients of the actor, the critic "
                            "and log_std; this model has other parameters")
        self.clipped = 0
        self._summary: tuple[float, ...] = ()

    def epoch(self, order: torch.Tensor, actions: torch.Tensor, logp: torch.Tensor,
              advantages: torch.Tensor, returns: torch.Tensor,
              old_params: torch.Tensor | None) -> None:
        self._order = order.numpy()
        self._actions = actions.numpy()
        self._logp, self._advantages = logp.numpy(), advantages.numpy()
        self._returns = returns.numpy()
        self._old_params = None if old_params is None else old_params.numpy()

    def step(self, mb: slice, report: bool = False) -> None:
        """One gradient step on the epoch's samples `mb`; `report` keeps its loss terms."""
        cfg, n = self._cfg, self._advantages[mb].shape[0]
        x = self._features[self._order[mb]]
        actor_inputs, params = _forward(self._actor, x)
        critic_inputs, values = _forward(self._critic, x)
        values = values[:, 0]
        actions, advantages = self._actions[mb], self._advantages[mb]

        if self._discrete:
            log_probs = log_softmax(params)
            probs = np.exp(log_probs)
            picked = actions.astype(np.int64)
            logp = np.take_along_axis(log_probs, picked[:, None], axis=1)[:, 0]
            entropy = -(probs * log_probs).sum(axis=1)
        else:
            std = np.exp(self._log_std)
            z = (actions - params) / std
            logp = -0.5 * (z * z + LOG_2PI).sum(axis=1) - self._log_std.sum()
            entropy = np.full(n, (0.5 * (1.0 + LOG_2PI) + self._log_std).sum(), np.float32)
        log_ratio = logp - self._logp[mb]
        ratio = np.exp(log_ratio)
        low, high = 1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef
        pg_unclipped = -advantages * ratio
        pg_clipped = -advantages * np.clip(ratio, low, high)
        inside = (ratio >= low) & (ratio <= high)
        self.clipped += int(np.count_nonzero(np.abs(ratio - 1.0) > cfg.clip_coef))

        d_logp = np.where((pg_unclipped > pg_clipped) | inside, -advantages, 0.0) * ratio / n
        kl_weight = self._kl_coef / n
        old = self._old_params[mb] if self._old_params is not None and kl_weight else None
        if self._discrete:
            onehot = np.zeros_like(probs)
            np.put_along_axis(onehot, picked[:, None], 1.0, axis=1)
            d_params = d_logp[:, None] * (onehot - probs)
            if cfg.ent_coef:
                d_params += (cfg.ent_coef / n) * probs * (log_probs + entropy[:, None])
            if old is not None:
                log_old = log_softmax(old)
                p_old = np.exp(log_old)
                kl = (p_old * (log_old - log_probs)).sum(axis=1)
                d_params += kl_weight * (probs * p_old.sum(axis=1, keepdims=True) - p_old)
        else:
            d_params = d_logp[:, None] * z / std
            d_log_std = (d_logp[:, None] * (z * z - 1.0)).sum(axis=0) - cfg.ent_coef
            if old is not None:
                var = std * std
                sq = (old - params) ** 2
                kl = (self._log_std - self._old_log_std
                      + (self._old_var + sq) / (2 * var) - 0.5).sum(axis=1)
                d_params += kl_weight * (params - old) / var
                d_log_std += kl_weight * (1.0 - (self._old_var + sq) / var).sum(axis=0)
            self._grad_log_std[:] = d_log_std
        d_values = (cfg.vf_coef / n) * (values - self._returns[mb])
        _backward(self._actor, actor_inputs, d_params.astype(np.float32, copy=False))
        _backward(self._critic, critic_inputs, d_values.astype(np.float32)[:, None])

        if report:
            pg_loss = float(np.maximum(pg_unclipped, pg_clipped).mean())
            v_loss = float(0.5 * np.square(values - self._returns[mb]).mean())
            entropy_mean = float(entropy.mean())
            loss = pg_loss - cfg.ent_coef * entropy_mean + cfg.vf_coef * v_loss
            if old is not None:
                loss += self._kl_coef * float(kl.mean())
            approx_kl = float(((ratio - 1.0) - log_ratio).mean())
            self._summary = (loss, pg_loss, v_loss, entropy_mean, approx_kl)
        self._flat.clip_grad_norm_(cfg.max_grad_norm)
        self._flat.step()

    def last(self) -> tuple[float, ...]:
        """(loss, policy loss, value loss, entropy, approx KL) of the last step reported."""
        return self._summary
