"""The actor-critic: separate policy and critic networks, as in the paper.

Vector observations: two tanh MLPs (the paper's 2 x 256; CartPole's default
2 x 64). Image
observations (uint8, e.g. Atari's 4 x 84 x 84 frame stack): two CNNs of
the paper's shape, three conv layers with 8x8, 4x4 and 11x11 kernels and
ReLU (RLlib's default filters for 84x84 input, which the paper used), or
with `shared_trunk` one such CNN under a policy head and a value head, as
CleanRL's and SB3's Atari networks share theirs: half the convolutions, so
a 4,096-frame update takes about half the two CNNs' time (5.2-6.0 s against
9.5-13.0 s on 2 threads; bench/learner.py cnn).

No torch.distributions (its argument validation costs more than the
forward pass): log-probabilities, entropies and KLs are written out for
the two action kinds. Sampling is minions.workload.rollout.sample's.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from minions.config import MAX_POLICY_PARAMS, WorkloadConfig
from minions.errors import WorkloadError
from minions.workload.envs import SpaceInfo

LOG_2PI = math.log(2 * math.pi)
OBS_CLIP = 10.0


def mlp(inputs: int, hidden: tuple[int, ...], outputs: int, out_gain: float) -> nn.Sequential:
    """Linear layers with tanh between, orthogonally initialised as in CleanRL's PPO
    (gain sqrt(2); the output layer `out_gain`, 0.01 for a policy head so the first
    policy is near uniform). The workload's networks and the learned scheduler's."""
    layers: list[nn.Module] = []
    width = inputs
    for h in hidden:
        layers += [_init(nn.Linear(width, h), math.sqrt(2)), nn.Tanh()]
        width = h
    layers.append(_init(nn.Linear(width, outputs), out_gain))
    return nn.Sequential(*layers)


CNN_FILTERS = ((16, 8, 4), (32, 4, 2))
"""(channels, kernel, stride) of the first two conv layers, 'same' padding."""
CNN_FEATURES = 256
"""Channels of the third conv layer, whose kernel covers what is left (11x11 for 84x84)."""


def _same_padding(size: int, kernel: int, stride: int) -> tuple[int, tuple[int, int]]:
    """Output size and (before, after) padding of TensorFlow's 'same' convolution."""
    out = -(-size // stride)
    total = max(0, (out - 1) * stride + kernel - size)
    return out, (total // 2, total - total // 2)


def cnn(obs_shape: tuple[int, ...], outputs: int, out_gain: float) -> nn.Sequential:
    """conv 8x8/4 -> conv 4x4/2 (both 'same') -> conv over the rest (valid) -> linear.

    Takes uint8 frames (C, H, W) or (H, W) and scales them to [0, 1] itself.
    """
    return nn.Sequential(*cnn_trunk(obs_shape), _init(nn.Linear(CNN_FEATURES, outputs), out_gain))


def cnn_trunk(obs_shape: tuple[int, ...]) -> nn.Sequential:
    """`cnn` without its linear output layer: uint8 frames -> CNN_FEATURES features."""
    channels, (h, w) = (obs_shape[0] if len(obs_shape) == 3 else 1), obs_shape[-2:]
    layers: list[nn.Module] = []
    for out_channels, kernel, stride in CNN_FILTERS:
        h, (top, bottom) = _same_padding(h, kernel, stride)
        w, (left, right) = _same_padding(w, kernel, stride)
        pad = nn.ZeroPad2d((left, right, top, bottom))
        # the first pad runs on the uint8 frames, a quarter of the floats' bytes
        layers += [pad, _ScaleFrames()] if not layers else [pad]
        layers += [_init(nn.Conv2d(channels, out_channels, kernel, stride), math.sqrt(2)),
                   nn.ReLU()]
        channels = out_channels
    layers += [_init(nn.Conv2d(channels, CNN_FEATURES, (h, w)), math.sqrt(2)), nn.ReLU(),
               nn.Flatten()]
    return nn.Sequential(*layers)


FORWARD_BATCH = {True: 256, False: 65_536}
"""Observations per forward of `in_batches` (images, vectors). A CNN's forward over
4,096 frames at once allocates its activations afresh (hundreds of MB) and took 0.91-0.94 s
on 2 threads; in slices of 256, 0.34-0.39 s (1 thread: 0.58 s against 0.61-1.03 s in
slices of 1,024)."""


def in_batches(forward: Callable[[torch.Tensor], torch.Tensor], obs: torch.Tensor,
               image: bool) -> torch.Tensor:
    """`forward(obs)` over a whole batch (no grad), FORWARD_BATCH observations at a time."""
    step = FORWARD_BATCH[image]
    if len(obs) <= step:
        return forward(obs)
    return torch.cat([forward(obs[i:i + step]) for i in range(0, len(obs), step)])


def _mlp_size(inputs: int, hidden: tuple[int, ...], outputs: int) -> int:
    widths = (inputs, *hidden, outputs)
    return sum(a * b + b for a, b in itertools.pairwise(widths))


def _cnn_trunk_size(obs_shape: tuple[int, ...]) -> int:
    channels, (h, w) = (obs_shape[0] if len(obs_shape) == 3 else 1), obs_shape[-2:]
    size = 0
    for out_channels, kernel, stride in CNN_FILTERS:
        size += channels * out_channels * kernel * kernel + out_channels
        h, w, channels = -(-h // stride), -(-w // stride), out_channels
    return size + channels * CNN_FEATURES * h * w + CNN_FEATURES


def policy_size(space: SpaceInfo, hidden: tuple[int, ...], shared_trunk: bool = False) -> int:
    """How many values ActorCritic(space, hidden, shared_trunk=...) holds (parameters and
    statistics buffers, all that travels as its weights), computed without building it."""
    if space.image:
        heads = _mlp_size(CNN_FEATURES, (), space.action_dim) + _mlp_size(CNN_FEATURES, (), 1)
        size = _cnn_trunk_size(space.obs_shape) * (1 if shared_trunk else 2) + heads
        obs_dim = 1
    else:
        obs_dim = math.prod(space.obs_shape)
        size = _mlp_size(obs_dim, hidden, space.action_dim) + _mlp_size(obs_dim, hidden, 1)
    log_std = 0 if space.discrete else space.action_dim
    return size + log_std + 2 * obs_dim + 1


def check_policy_size(space: SpaceInfo, hidden: tuple[int, ...],
                      shared_trunk: bool = False) -> None:
    """Refuse, before anything is built, a policy over MAX_POLICY_PARAMS values."""
    size = policy_size(space, hidden, shared_trunk)
    if size > MAX_POLICY_PARAMS:
        kind = "CNN" if space.image else f"hidden_sizes {','.join(map(str, hidden))}"
        raise WorkloadError(
            f"the policy for observations {space.obs_shape} ({kind}) would hold {size:,} "
            f"values, more than the {MAX_POLICY_PARAMS:,} a policy may hold; use narrower "
            f"hidden_sizes (or smaller frames)")


class _ScaleFrames(nn.Module):
    """uint8 frames -> float in [0, 1], with a channel axis for (H, W) frames.

    Where a backward may follow (grad mode on: the learner's minibatch steps) the
    floats are channels-last, and so is every activation after them: oneDNN's CPU
    convolutions train faster on that layout (a minibatch step of 256 frames through
    the trunk took 83 ms against 124-155 ms), while a forward alone is as fast or
    faster in torch's default one (an actor's step of 8 frames: 1.8 ms against
    3.3 ms). Only the activations change layout; the weights keep the default.
    """

    def __init__(self) -> None:
        super().__init__()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 3:
            x = x.unsqueeze(1)
        layout = torch.channels_last if torch.is_grad_enabled() else torch.contiguous_format
        return x.to(dtype=torch.float32, memory_format=layout).mul_(1.0 / 255.0)


def _init(layer: nn.Module, gain: float) -> nn.Module:
    assert isinstance(layer, nn.Linear | nn.Conv2d)
    nn.init.orthogonal_(layer.weight, gain)
    assert layer.bias is not None
    nn.init.zeros_(layer.bias)
    return layer


class ActorCritic(nn.Module):
    """pi(a|s) and V(s) as two networks; a state-independent log std for Box actions.

    `hidden` sizes the MLPs of vector observations; image observations get
    the CNN (and must not ask for `normalize_obs`: frames are scaled by 1/255).
    `actor` and `critic` are the two networks above `trunk`, which is an identity
    unless `shared_trunk` (image observations only) makes it one CNN for both:
    then `actor` and `critic` are its linear heads.

    The observation statistics (`obs_mean`, `obs_var`) and the return
    variance used for reward scaling (`ret_var`) are buffers: they travel
    with the weights and land in checkpoints, so actors and the learner of a
    round normalise alike. The driver sets them between rounds.
    """

    obs_mean: torch.Tensor
    obs_var: torch.Tensor
    ret_var: torch.Tensor

    def __init__(self, space: SpaceInfo, hidden: tuple[int, ...],
                 normalize_obs: bool = False, log_std_init: float = 0.0,
                 shared_trunk: bool = False) -> None:
        check_policy_size(space, hidden, shared_trunk)
        super().__init__()
        self.discrete = space.discrete
        self.action_dim = space.action_dim
        self.image = space.image
        self.normalize_obs = normalize_obs
        self.trunk: nn.Module = nn.Identity()
        if space.image:
            if normalize_obs:
                raise WorkloadError(
                    f"normalize_obs is for vector observations; these are images "
                    f"{space.obs_shape} (uint8, scaled by 1/255): set normalize_obs = false")
            obs_dim = 1  # the statistics buffers are unused
            if shared_trunk:
                self.trunk = cnn_trunk(space.obs_shape)
                self.actor: nn.Module = _init(nn.Linear(CNN_FEATURES, space.action_dim), 0.01)
                self.critic: nn.Module = _init(nn.Linear(CNN_FEATURES, 1), 1.0)
            else:
                self.actor = cnn(space.obs_shape, space.action_dim, out_gain=0.01)
                self.critic = cnn(space.obs_shape, 1, out_gain=1.0)
        else:
            if shared_trunk:
                raise WorkloadError(
                    f"shared_trunk is for image observations (one CNN under both heads); "
                    f"these are vectors {space.obs_shape}, whose policy and critic are "
                    f"separate MLPs: set shared_trunk = false")
            obs_dim = int(np.prod(space.obs_shape))
            self.actor = mlp(obs_dim, hidden, space.action_dim, out_gain=0.01)
            self.critic = mlp(obs_dim, hidden, 1, out_gain=1.0)
        if not self.discrete:
            self.log_std = nn.Parameter(torch.full((space.action_dim,), float(log_std_init)))
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_var", torch.ones(obs_dim))
        self.register_buffer("ret_var", torch.ones(1))

    @classmethod
    def for_workload(cls, space: SpaceInfo, cfg: WorkloadConfig) -> ActorCritic:
        """The policy a workload asks for on `space` (what every function builds)."""
        return cls(space, cfg.hidden_sizes, cfg.normalize_obs, cfg.log_std_init,
                   cfg.shared_trunk)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """What the networks see: the trunk's output over normalised observations."""
        if self.normalize_obs:
            scaled = (obs - self.obs_mean) * torch.rsqrt(self.obs_var + 1e-8)
            obs = scaled.clamp(-OBS_CLIP, OBS_CLIP)
        return self.trunk(obs)

    def policy_network(self) -> nn.Sequential:
        """Normalised observations -> distribution params: the trunk, then the actor."""
        return nn.Sequential(self.trunk, self.actor)

    def reward_scale(self) -> float:
        """Rewards are divided by this (the std of the discounted return) when scaled."""
        return float(torch.sqrt(self.ret_var + 1e-8))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.features(obs)).squeeze(-1)

    def dist_params(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits (Discrete) or means (Box) of the action distribution."""
        return self.actor(self.features(obs))

    def numpy_dist_params(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """`dist_params` as a numpy function of float32 observations, for the actor's
        step loop: a copy of the weights as they are now (None for a CNN). A step of a
        small MLP costs torch's dispatch more than its arithmetic (Hopper's 2 x 64
        actor: 1,024 sampled steps took 0.29 s this way, 0.41 s through torch); the
        values agree to float32 rounding."""
        if self.image:
            return None
        layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
                  for m in self.actor.children() if isinstance(m, nn.Linear)]
        mean, inv_std = None, None
        if self.normalize_obs:
            mean = self.obs_mean.numpy().copy()
            inv_std = (1.0 / np.sqrt(self.obs_var.numpy() + np.float32(1e-8))).astype(np.float32)

        def forward(obs: np.ndarray) -> np.ndarray:
            x = obs
            if mean is not None:
                x = np.clip((x - mean) * inv_std, -OBS_CLIP, OBS_CLIP)
            for i, (weight, bias) in enumerate(layers):
                x = x @ weight + bias
                if i < len(layers) - 1:
                    x = np.tanh(x)
            return x

        return forward

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log-probabilities of `actions`, entropies, values, distribution params)."""
        x = self.features(obs)
        params = self.actor(x)
        return (*self.logp_entropy(params, actions), self.critic(x).squeeze(-1), params)

    def logp_entropy(
        self, params: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            log_probs = torch.log_softmax(params, dim=-1)
            logp = log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
            entropy = -(log_probs.exp() * log_probs).sum(-1)
            return logp, entropy
        log_std = self.log_std
        z = (actions - params) / log_std.exp()
        logp = -0.5 * (z.square() + LOG_2PI).sum(-1) - log_std.sum()
        entropy = (0.5 * (1.0 + LOG_2PI) + log_std).sum().expand(params.shape[0])
        return logp, entropy

    def kl(
        self,
        p: torch.Tensor,
        q: torch.Tensor,
        p_log_std: torch.Tensor | None = None,
        q_log_std: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-state KL(P || Q) between the distributions with params p and q.

        For Box actions the log stds default to this policy's own, so pass
        the other policy's where it differs.
        """
        if self.discrete:
            log_p, log_q = torch.log_softmax(p, -1), torch.log_softmax(q, -1)
            return (log_p.exp() * (log_p - log_q)).sum(-1)
        ls_p = self.log_std if p_log_std is None else p_log_std
        ls_q = self.log_std if q_log_std is None else q_log_std
        var_p, var_q = (2 * ls_p).exp(), (2 * ls_q).exp()
        return (ls_q - ls_p + (var_p + (p - q).square()) / (2 * var_q) - 0.5).sum(-1)
