"""FlatAdam over an AdamState makes torch's Adam + clip_grad_norm_ update, on one flat
buffer, and a runtime's learner never imports torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from torch import nn

from minions.config import WorkloadConfig
from minions.workload.flat_adam import AdamLike, FlatAdam
from minions.workload.ppo import make_optimizer
from minions.workload.state import load_optimizer, optimizer_to_arrays


def torch_adam(net: nn.Module, cfg: WorkloadConfig) -> torch.optim.Adam:
    """torch's own Adam with make_optimizer's settings: the reference."""
    return torch.optim.Adam(net.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)


def _net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 3))
    net.register_parameter("log_std", nn.Parameter(torch.zeros(3)))
    return net


def _loss(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return (net(x) * 40.0).square().mean() + net.log_std.sum()  # large: the clip acts


def _copy(net: nn.Module) -> nn.Module:
    twin = _net(1)
    twin.load_state_dict(net.state_dict())
    return twin


def _torch_steps(net: nn.Module, opt: torch.optim.Optimizer, xs: list[torch.Tensor]) -> list[float]:
    norms = []
    for x in xs:
        opt.zero_grad()
        _loss(net, x).backward()
        norms.append(float(nn.utils.clip_grad_norm_(net.parameters(), 0.5)))
        opt.step()
    return norms


def _flat_steps(net: nn.Module, opt: AdamLike, xs: list[torch.Tensor]) -> list[float]:
    norms = []
    with FlatAdam(net, opt) as flat:
        for x in xs:
            flat.zero_grad()
            _loss(net, x).backward()
            norms.append(float(flat.clip_grad_norm_(0.5)))
            flat.step()
    return norms


def _assert_same(a: nn.Module, b: nn.Module) -> None:
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=name)


def test_updates_match_torch_adam_with_clipping_and_the_state_round_trips() -> None:
    cfg = WorkloadConfig(learning_rate=1e-2)
    xs = [torch.randn(16, 5, generator=torch.Generator().manual_seed(i)) for i in range(12)]
    reference, flat_net = _net(0), _net(0)
    ref_opt, flat_opt = torch_adam(reference, cfg), make_optimizer(flat_net, cfg)

    # a fresh Adam, then one that goes on from the moments the first update wrote back
    for part in (xs[:6], xs[6:]):
        ref_norms = _torch_steps(reference, ref_opt, part)
        flat_norms = _flat_steps(flat_net, flat_opt, part)
        np.testing.assert_allclose(flat_norms, ref_norms, rtol=1e-5)
        _assert_same(reference, flat_net)
    assert max(ref_norms) > 0.5  # the clip was in play

    ref_state, flat_state = optimizer_to_arrays(reference, ref_opt), \
        optimizer_to_arrays(flat_net, flat_opt)
    assert ref_state.keys() == flat_state.keys()
    for key, value in ref_state.items():
        np.testing.assert_allclose(flat_state[key], value, rtol=1e-5, atol=1e-8, err_msg=key)
    assert float(flat_state["0.weight/step"]) == 12.0

    # after close the parameters own their storage and have no gradient
    for p in flat_net.parameters():
        assert p.grad is None
        assert p.data.untyped_storage().nbytes() == p.numel() * p.element_size()


def test_parameters_of_different_step_counts_keep_their_own_bias_correction() -> None:
    """A state may come from elsewhere (the wire, a checkpoint) with counts that differ."""
    cfg = WorkloadConfig(learning_rate=1e-2)
    xs = [torch.randn(16, 5, generator=torch.Generator().manual_seed(i)) for i in range(3)]
    reference = _net(0)
    ref_opt = torch_adam(reference, cfg)
    _torch_steps(reference, ref_opt, xs[:2])
    state = optimizer_to_arrays(reference, ref_opt)
    state["log_std/step"] = np.float32(7.0)
    state = {k: np.asarray(v, np.float32) for k, v in state.items()}
    flat_net = _copy(reference)
    flat_opt = make_optimizer(flat_net, cfg)
    load_optimizer(flat_net, flat_opt, state)
    load_optimizer(reference, ref_opt, state)

    _torch_steps(reference, ref_opt, xs[2:])
    _flat_steps(flat_net, flat_opt, xs[2:])
    _assert_same(reference, flat_net)
    after = optimizer_to_arrays(flat_net, flat_opt)
    assert float(after["log_std/step"]) == 8.0 and float(after["0.weight/step"]) == 3.0


def test_refuses_what_it_would_not_compute_alike() -> None:
    net = _net(0)
    with pytest.raises(ValueError, match="weight decay"):
        FlatAdam(net, torch.optim.Adam(net.parameters(), weight_decay=0.1))


NO_DYNAMO = """
import sys
from minions.config import WorkloadConfig
from minions.runtime.functions import warm_up
from minions.workload.envs import describe, make_vector_env
from minions.workload.policy import ActorCritic
from minions.workload.ppo import make_optimizer, ppo_update
from minions.workload.rollout import sample
from minions.workload.state import load_optimizer, optimizer_to_arrays

warm_up("learner")
envs = make_vector_env("CartPole-v1", 2)
batch = sample(ActorCritic(describe("CartPole-v1"), (8,)), envs, 8, 0.99, seed=0).arrays
envs.close()
for numpy_update in (True, False):
    cfg = WorkloadConfig(hidden_sizes=(8,), minibatch_size=8, epochs=2,
                         numpy_update=numpy_update)
    model = ActorCritic(describe("CartPole-v1"), cfg.hidden_sizes)
    optimizer = make_optimizer(model, cfg)
    for _ in range(2):  # the second update starts from the moments the first wrote back
        ppo_update(model, optimizer, batch, cfg, kl_coef=0.1, seed=0)
        state = optimizer_to_arrays(model, optimizer)
        optimizer = make_optimizer(model, cfg)
        load_optimizer(model, optimizer, state)
    assert float(state["actor.0.weight/step"]) == 8.0, state["actor.0.weight/step"]
print("dynamo" if "torch._dynamo" in sys.modules else "none")
"""


def test_a_learner_never_imports_torch_dynamo() -> None:
    """Building a torch.optim.Adam would import it: 1.4-1.6 s of every learner's cold
    start and of the fork server's template (minions.workload.flat_adam)."""
    done = subprocess.run([sys.executable, "-c", NO_DYNAMO], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[-1] == "none"
