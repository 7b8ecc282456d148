"""The learner's torch threads fit the CPUs other processes leave free."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from minions.runtime.cpus import CpuShare, FittedThreads, ThreadChoice

SPIN = [sys.executable, "-c", "while True: pass"]

# the tests read which CPUs the machine's other processes keep busy: nothing else may run
pytestmark = pytest.mark.alone


@pytest.fixture
def spinner() -> Iterator[subprocess.Popen[bytes]]:
    """Another process keeping one core busy, as in the issue's measurement."""
    proc = subprocess.Popen(SPIN)
    time.sleep(0.3)
    yield proc
    proc.kill()
    proc.wait()


def _window(share: CpuShare, seconds: float, work: threading.Thread | None = None) -> float:
    share.begin()
    if work is not None:
        work.start()
    time.sleep(seconds)
    if work is not None:
        work.join()
    share.end()
    assert share.others is not None
    return share.others


def _settle(share: CpuShare, quiet: float = 0.3, within_s: float = 20.0) -> None:
    """Wait until a window sees the machine quiet. The lock keeps other tests away, but
    not the processes an earlier test left exiting: a 50 ms probe in CI once read one
    of those as a busy core (1 thread of 2)."""
    deadline = time.monotonic() + within_s
    while _window(share, 0.3) > quiet:
        assert time.monotonic() < deadline, (
            f"other processes kept {share.others:.2f} CPUs busy for {within_s:.0f} s: "
            "the test needs a quiet machine")


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to share one")
def test_a_busy_core_costs_the_learner_a_thread(spinner: subprocess.Popen[bytes]) -> None:
    share = CpuShare()
    busy = _window(share, 0.6)
    assert busy >= 0.7, busy  # the spinner's core
    assert share.threads(len(share.cpus)) == len(share.cpus) - 1
    assert share.threads(1) == 1  # never more than the function's vCPUs, never fewer than 1
    spinner.kill()
    spinner.wait()
    quiet = _window(share, 0.6)
    assert quiet <= busy - 0.6, (quiet, busy)


def test_the_functions_own_work_is_not_contention() -> None:
    """Its own threads are what it is measuring for: they must not count as others'."""
    share = CpuShare()
    _settle(share)
    baseline = _window(share, 0.5)

    def spin() -> None:
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            pass

    own = _window(share, 0.5, threading.Thread(target=spin))
    assert own <= baseline + 0.3, (own, baseline)


def test_the_first_call_probes_before_it_has_a_window() -> None:
    share = CpuShare()
    started = time.monotonic()
    threads = share.threads(4)
    assert share.others is not None and 1 <= threads <= min(4, len(share.cpus))
    assert time.monotonic() - started < 0.5


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to share one")
def test_contention_that_starts_inside_a_call_is_met_at_the_next_epoch() -> None:
    """A window per epoch: a process that starts mid-update costs the update a thread
    from the next epoch on, not only from the next call."""
    threads = [0]
    share = CpuShare()
    limit = len(share.cpus)
    _settle(share)  # the fit on entering uses this quiet window, not a 50 ms probe
    fitted = FittedThreads(share, limit, lambda n: threads.__setitem__(0, n),
                           lambda: threads[0], 4, ThreadChoice(recheck=0))  # contention only
    with fitted:
        assert threads[0] == limit, share.others
        time.sleep(0.6)             # epoch 1, quiet
        fitted.refit()
        assert threads[0] == limit
        spinner = subprocess.Popen(SPIN)
        try:
            time.sleep(0.6)         # epoch 2: another process took a core
            fitted.refit()
            assert threads[0] == limit - 1, share.others
        finally:
            spinner.kill()
            spinner.wait()
        time.sleep(0.6)             # epoch 3: the core is free again
        fitted.refit()
        assert threads[0] == limit, share.others


def _epochs(choice: ThreadChoice, cap: int, seconds_on: dict[int, float], epochs: int
            ) -> list[int]:
    """The thread counts of one call's epochs, epoch k taking seconds_on[threads]."""
    ran = [choice.start(cap, epochs)]
    for k in range(1, epochs):
        ran.append(choice.next(cap, ran[-1], None if k == 1 else seconds_on[ran[-1]]))
    return ran


def test_the_fastest_count_is_timed_once_then_kept() -> None:
    """Epoch 1 is not timed (it holds the update's preparation); epochs 2 to 5 time 2
    threads and 1 in turn, and the faster runs the rest of the call and the next calls."""
    choice = ThreadChoice(recheck=3)
    slow_on_two = {2: 0.077, 1: 0.050}
    assert _epochs(choice, 2, slow_on_two, 10) == [2, 2, 1, 2, 1] + [1] * 5
    assert choice.best == {2: 1}
    assert choice.timed == pytest.approx({2: 2 * 0.077, 1: 2 * 0.050})
    for _ in range(3):  # `recheck` calls keep it without timing
        assert _epochs(choice, 2, slow_on_two, 10) == [1] * 10
    # then it times again: a count that became faster is taken
    fast_on_two = {2: 0.030, 1: 0.050}
    assert _epochs(choice, 2, fast_on_two, 10) == [1, 2, 1, 2, 1] + [2] * 5
    assert choice.best == {2: 2}


def test_four_cpus_time_four_two_and_one() -> None:
    choice = ThreadChoice()
    assert ThreadChoice.candidates(4) == [4, 2, 1] and ThreadChoice.candidates(3) == [3, 1]
    assert _epochs(choice, 4, {4: 0.09, 2: 0.05, 1: 0.07}, 9) == [4, 4, 2, 1, 4, 2, 1, 2, 2]
    assert choice.best == {4: 2}


def test_a_change_of_free_cpus_abandons_the_timing_until_the_next_call() -> None:
    choice = ThreadChoice()
    assert choice.start(2, 10) == 2
    assert choice.next(2, 2, None) == 2
    assert choice.next(1, 2, 0.5) == 1   # another process took a core: no timing under it
    assert choice.next(1, 1, 0.05) == 1
    assert choice.best == {}
    assert _epochs(choice, 2, {2: 0.04, 1: 0.05}, 6) == [2, 2, 1, 2, 1, 2]  # in the next
    assert choice.best == {2: 2}


def test_one_free_cpu_or_recheck_0_never_times() -> None:
    assert _epochs(ThreadChoice(), 1, {1: 0.05}, 5) == [1] * 5
    never = ThreadChoice(recheck=0)
    assert _epochs(never, 2, {2: 0.09, 1: 0.05}, 5) == [2] * 5 and never.best == {}


def test_the_timing_fits_the_calls_epochs() -> None:
    """CartPole's and Atari's 4 epochs time one each of 2 and 1 (epochs 2 and 3) and
    choose for epoch 4; 3 epochs have one timed window for two counts and time none, so
    no call is left with an unfinished timing that runs an epoch on the slower count."""
    four = ThreadChoice()
    assert _epochs(four, 2, {2: 0.09, 1: 0.05}, 4) == [2, 2, 1, 1]
    assert four.best == {2: 1} and four.timed == {2: 0.09, 1: 0.05}
    three = ThreadChoice()
    for _ in range(3):
        assert _epochs(three, 2, {2: 0.04, 1: 0.09}, 3) == [2, 2, 2]
    assert three.best == {}


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to choose from")
def test_a_real_update_times_both_counts_and_its_arithmetic_stays_the_same() -> None:
    """Hopper's 2 x 64 update through the runtime's FittedThreads and ThreadChoice: epochs
    2 to 5 are timed on 2 threads and 1 in turn, the rest run on the faster, and the
    weights are bit for bit those of the same update on one thread (torch's CPU kernels
    here reduce alike on 1 and 2 threads), so the choice changes the time, not the run."""
    import copy

    import numpy as np
    import torch

    from minions.config import load_config
    from minions.workload.envs import describe
    from minions.workload.policy import ActorCritic
    from minions.workload.ppo import make_optimizer, ppo_update

    cfg = load_config(None, {"preset": "mujoco-fast"}, {"env_id": "Hopper-v5"}).workload
    space = describe(cfg.env_id)
    rng = np.random.default_rng(0)
    steps, envs = 256, 2
    batch = {"obs": rng.standard_normal((steps, envs, 11)).astype(np.float32),
             "actions": rng.standard_normal((steps, envs, 3)).astype(np.float32),
             "logp": rng.standard_normal((steps, envs)).astype(np.float32) - 1,
             "values": rng.standard_normal((steps, envs)).astype(np.float32),
             "rewards": rng.standard_normal((steps, envs)).astype(np.float32),
             "bootstrap": np.zeros((steps, envs), np.float32),
             "dones": rng.random((steps, envs)) < 0.01,
             "last_values": np.zeros(envs, np.float32)}
    torch.manual_seed(0)
    base = ActorCritic(space, cfg.hidden_sizes)
    before = torch.get_num_threads()
    share = CpuShare()
    _settle(share)
    choice = ThreadChoice()
    ran: list[int] = []

    def set_threads(n: int) -> None:
        torch.set_num_threads(n)

    def between_epochs() -> None:
        ran.append(torch.get_num_threads())
        fitted.refit()

    try:
        torch.set_num_threads(2)
        chosen = copy.deepcopy(base)
        fitted = FittedThreads(share, 2, set_threads, torch.get_num_threads, cfg.epochs,
                               choice)
        with fitted:
            ppo_update(chosen, make_optimizer(chosen, cfg), batch, cfg, 0.0, seed=1,
                       between_epochs=between_epochs)
        ran.append(torch.get_num_threads())
        torch.set_num_threads(1)
        plain = copy.deepcopy(base)
        ppo_update(plain, make_optimizer(plain, cfg), batch, cfg, 0.0, seed=1)
    finally:
        torch.set_num_threads(before)
    if 2 in choice.best:   # the machine stayed quiet: the timing was made
        assert ran[:5] == [2, 2, 1, 2, 1] and set(ran[5:]) == {choice.best[2]}, ran
        assert choice.best[2] == min(choice.timed, key=choice.timed.__getitem__)
        assert all(t > 0 for t in choice.timed.values()), choice.timed
    else:                  # another process took a core mid-timing: no choice under it
        assert 1 in ran, ran
    assert all(torch.equal(a, b) for a, b in zip(chosen.parameters(), plain.parameters(),
                                                 strict=True))
