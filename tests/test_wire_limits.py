"""What a token holder can make a function hold or compute, and the numbers it accepts.

Memory: an array's buffer grows with the bytes that arrived (never a
declaration's size up front), compressed chunks expand at most MAX_EXPANSION
times, policies are capped in size, and the caches of a warm function stay
small. Numbers: NaN and inf are refused on both sides of the wire; a run
whose learner answers with them stops with its checkpoint intact.
"""

from __future__ import annotations

import json
import math
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import lz4.block
import numpy as np
import pytest
import torch

from minions import serde
from minions.client import channel_options
from minions.config import MAX_POLICY_PARAMS, WorkloadConfig, load_config
from minions.errors import ConfigError, WireError, WorkloadError
from minions.placement import Ready
from minions.protocol import Arrays, LearnTask, SampleTask
from minions.runtime import functions
from minions.runtime.functions import ActorFunction, LearnerFunction
from minions.serde import (
    EXPANSION_ALLOWANCE,
    MAX_EXPANSION,
    ArrayAssembler,
    array_chunks,
    arrays_to_chunks,
    assemble,
    content_hash,
    state_hash,
)
from minions.testing import kill_resume
from minions.v1 import function_pb2 as pb
from minions.v1 import function_pb2_grpc as pb_grpc
from minions.workload.envs import SpaceInfo, describe
from minions.workload.policy import ActorCritic, policy_size
from minions.workload.ppo import make_optimizer
from minions.workload.state import optimizer_to_arrays, weights_to_arrays
from tests.test_runtime_wire import auth, still_serves

MiB = 1 << 20
CFG = WorkloadConfig(hidden_sizes=(8,), num_envs=2, steps_per_env=16, epochs=1,
                     minibatch_size=16)
BOX_CFG = WorkloadConfig(env_id="Pendulum-v1", hidden_sizes=(8,), num_envs=2,
                         steps_per_env=16, epochs=1, minibatch_size=16)


# ----------------------------------------------------------------------------- memory


def raw_chunk(name: str, offset: int, data: bytes, shape: list[int] | None = None
              ) -> pb.ArrayChunk:
    return pb.ArrayChunk(name=name, dtype="|u1", shape=shape or [], offset=offset, data=data)


def test_a_declared_4_gib_array_takes_only_what_arrived() -> None:
    first = raw_chunk("x", 0, bytes(MiB), shape=[4 << 30])
    tracemalloc.start()
    try:
        probe = np.empty(64 * MiB, np.uint8)  # tracemalloc sees numpy's buffers
        assert tracemalloc.get_traced_memory()[0] >= 64 * MiB
        del probe
        tracemalloc.reset_peak()
        assembler = ArrayAssembler(max_total_bytes=8 << 30)
        assembler.add(first)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * MiB, f"{peak / MiB:.0f} MiB held after one 1 MiB chunk"
    with pytest.raises(WireError, match="incomplete"):
        assembler.finish()


def test_an_array_buffer_is_allocated_once_the_bytes_sent_pay_for_it() -> None:
    nbytes = 256 * MiB  # over what one 1 MiB chunk pays for (128 MiB + 16 MiB), under two
    assert MAX_EXPANSION * MiB + EXPANSION_ALLOWANCE < nbytes <= 2 * MAX_EXPANSION * MiB
    assembler = ArrayAssembler(max_total_bytes=1 << 30)
    tracemalloc.start()
    try:
        assembler.add(raw_chunk("x", 0, bytes(MiB), shape=[nbytes]))
        after_one = tracemalloc.get_traced_memory()[0]
        assembler.add(raw_chunk("x", MiB, bytes(MiB)))
        after_two = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after_one < 8 * MiB
    assert after_two >= nbytes  # the whole buffer now, the pieces copied in


def frames(n: int, seed: int = 0) -> np.ndarray:
    """Frame-like bytes: a mostly flat background with noisy rows (~20x with LZ4)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 84, 84), np.uint8)
    out[:, 40:44] = rng.integers(0, 255, (n, 4, 84), dtype=np.uint8)
    return out


@pytest.mark.parametrize("compress", [True, False], ids=["lz4", "raw"])
def test_arrays_kept_in_pieces_before_their_buffer_round_trip_exactly(compress: bool) -> None:
    # 48 MiB in 1 MiB chunks: with LZ4 the first chunks do not pay for the buffer, so it
    # comes later, while their decompressions may still run
    array = frames(48 * MiB // (84 * 84) + 1)
    chunks = list(array_chunks("obs", array, compress=compress))
    assert all((c.compression == pb.COMPRESSION_LZ4) == compress for c in chunks)
    if compress:
        first = len(chunks[0].data)
        assert MAX_EXPANSION * first + EXPANSION_ALLOWANCE < array.nbytes
    back = assemble([*chunks, *array_chunks("w", np.arange(5, dtype=np.float32))])
    np.testing.assert_array_equal(back["obs"], array)
    np.testing.assert_array_equal(back["w"], np.arange(5, dtype=np.float32))
    assert back["obs"].flags.writeable


def test_chunks_expanding_past_the_cap_are_refused_before_decompressing() -> None:
    zeros = lz4.block.compress(bytes(MiB), store_size=False)  # ~250x
    assembler = ArrayAssembler(max_total_bytes=2 << 30)
    accepted = 0
    with pytest.raises(WireError, match=f"more than {MAX_EXPANSION} times the bytes it sent"):
        for i in range(1024):
            assembler.add(pb.ArrayChunk(name="bomb", dtype="|u1", shape=[1 << 30] if i == 0
                                        else [], offset=i * MiB, data=zeros,
                                        compression=pb.COMPRESSION_LZ4, raw_size=MiB))
            accepted += 1
    assert 0 < accepted * MiB <= MAX_EXPANSION * accepted * len(zeros) + EXPANSION_ALLOWANCE
    assert accepted < 64  # the allowance ran out long before the 1 GiB declared


def test_real_atari_frames_stay_well_inside_the_expansion_cap() -> None:
    pytest.importorskip("ale_py")
    from minions.workload.envs import make_vector_env

    envs = make_vector_env("ALE/Pong-v5", 8)  # the atari preset: 8 envs x 128 steps
    envs.action_space.seed(0)
    obs, _ = envs.reset(seed=0)
    stacked = np.zeros((128, *obs.shape), np.uint8)
    for t in range(128):
        stacked[t] = obs
        obs = envs.step(envs.action_space.sample())[0]
    envs.close()
    chunks = list(arrays_to_chunks({"obs": stacked}))
    ratio = sum(c.raw_size or len(c.data) for c in chunks) / sum(len(c.data) for c in chunks)
    assert 20 < ratio < MAX_EXPANSION / 1.5, ratio  # Pong: ~75x, the most compressible
    np.testing.assert_array_equal(assemble(chunks)["obs"], stacked)


def test_long_array_names_are_refused() -> None:
    with pytest.raises(WireError, match="longer than 256"):
        assemble([raw_chunk("n" * 10_000, 0, b"x", shape=[1])])


# ----------------------------------------------------------------------------- policy size


@pytest.mark.parametrize("space, hidden, shared", [
    (SpaceInfo((4,), True, 2), (64, 64), False),
    (SpaceInfo((17,), False, 6), (256, 256), False),
    (SpaceInfo((4, 84, 84), True, 18, image=True), (256, 256), False),
    (SpaceInfo((4, 84, 84), True, 18, image=True), (256, 256), True),
    (SpaceInfo((84, 84), True, 6, image=True), (256,), False),
    (SpaceInfo((3, 100, 90), False, 3, image=True), (256,), False),
    (SpaceInfo((3, 100, 90), False, 3, image=True), (256,), True),
], ids=["cartpole", "mujoco", "atari", "atari-shared", "gray-frame", "color-box",
        "color-box-shared"])
def test_policy_size_is_the_built_policys(space: SpaceInfo, hidden: tuple[int, ...],
                                          shared: bool) -> None:
    built = ActorCritic(space, hidden, shared_trunk=shared)
    assert policy_size(space, hidden, shared) == sum(t.numel()
                                                     for t in built.state_dict().values())


def test_a_policy_over_the_cap_is_refused_before_it_is_built() -> None:
    space = SpaceInfo((4,), True, 2)
    hidden = (16384, 610)  # passes the config's check of the hidden layers, not this one
    assert WorkloadConfig(hidden_sizes=hidden).hidden_sizes == hidden
    assert policy_size(space, hidden) > MAX_POLICY_PARAMS
    tracemalloc.start()
    try:
        with pytest.raises(WorkloadError, match="more than the 20,000,000"):
            ActorCritic(space, hidden)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * MiB
    with pytest.raises(WorkloadError, match="smaller frames"):
        ActorCritic(SpaceInfo((4, 1000, 1000), True, 6, image=True), (256,))


def test_the_driver_refuses_huge_hidden_sizes_at_config_time() -> None:
    with pytest.raises(ConfigError, match=r"`workload\.hidden_sizes`.*20,000,000"):
        load_config(None, {}, {"hidden_sizes": "4096,4096,4096"})
    assert load_config(None, {}, {"hidden_sizes": "1024,1024"}).workload.hidden_sizes \
        == (1024, 1024)


# ----------------------------------------------------------------------------- caches


def sample_task(cfg: WorkloadConfig, num_envs: int = 2) -> tuple[SampleTask, Arrays]:
    w = weights_to_arrays(ActorCritic(describe(cfg.env_id), cfg.hidden_sizes))
    return SampleTask(cfg, content_hash(w), w, 1, num_envs, 4), w


def test_an_actor_keeps_a_few_envs_and_policies_and_closes_the_envs_it_drops(
        in_process: None) -> None:
    actor = ActorFunction()
    try:
        first = None
        for n in range(1, functions.ENV_CACHE + 3):
            actor.sample(sample_task(CFG, num_envs=n)[0])
            if first is None:
                first = actor._envs.values()[0][0]
        assert len(actor._envs) == functions.ENV_CACHE
        assert first is not None and first.closed
        assert not any(envs.closed for envs, _ in actor._envs.values())
        for width in range(4, 4 + functions.POLICY_CACHE + 3):
            cfg = WorkloadConfig(hidden_sizes=(width,), num_envs=2, steps_per_env=4)
            assert actor.sample(sample_task(cfg)[0]).stats.env_steps == 8
        assert len(actor._policies._by_key) == functions.POLICY_CACHE
    finally:
        actor.close()


def test_a_learner_keeps_a_few_env_descriptions(in_process: None) -> None:
    learner = LearnerFunction()
    ids = ["CartPole-v0", "CartPole-v1", "Acrobot-v1", "MountainCar-v0",
           "MountainCarContinuous-v0", "Pendulum-v1", "InvertedPendulum-v5",
           "InvertedDoublePendulum-v5", "Reacher-v5", "Swimmer-v5"]
    assert len(ids) > functions.SPACE_CACHE
    for env_id in ids:
        assert learner._space(env_id).obs_shape == describe(env_id).obs_shape
    assert len(learner._spaces) == functions.SPACE_CACHE
    dropped: list[int] = []
    small = functions._LRU[str, int](2, drop=dropped.append)
    for i in range(5):
        assert small.get(str(i), lambda i=i: i) == i
    assert small.get("4", lambda: -1) == 4 and len(small) == 2 and dropped == [0, 1, 2]


# ----------------------------------------------------------------------------- real runtime


@pytest.fixture
def stub(runtime: Ready) -> Iterator[pb_grpc.FunctionStub]:
    assert runtime.address
    with grpc.insecure_channel(runtime.address, options=channel_options()) as channel:
        yield pb_grpc.FunctionStub(channel)


def refusal(call: Callable[[], object]) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        result = call()
        if isinstance(result, Iterator):
            list(result)
    return info.value.code(), info.value.details()


def sample_request(edit: Callable[[Arrays], None] | None = None, cfg: WorkloadConfig = CFG,
                   workload_json: str | None = None) -> pb.SampleRequest:
    _, w = sample_task(cfg)
    if edit is not None:
        edit(w)
    request = serde.sample_request_to_proto(SampleTask(cfg, content_hash(w), w, 3, 2, 16))
    if workload_json is not None:
        request.workload_json = workload_json
    return request


def deep_json() -> str:
    return "[" * 5000 + "]" * 5000


def set_value(name: str, value: float, index: tuple[int, ...] | None = None
              ) -> Callable[[Arrays], None]:
    def edit(arrays: Arrays) -> None:
        array = arrays[name].copy()
        array[index if index is not None else (0,) * array.ndim] = value
        arrays[name] = array
    return edit


def test_hostile_sample_requests_are_refused_and_the_runtime_keeps_serving(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str) -> None:
    huge = WorkloadConfig(hidden_sizes=(16384, 610), num_envs=2, steps_per_env=16)
    huge_json = huge.to_json()
    cases: dict[str, tuple[pb.SampleRequest, str]] = {
        "NaN weight": (sample_request(set_value("actor.0.weight", math.nan)),
                       "weights hold NaN or inf (e.g. 'actor.0.weight')"),
        "inf weight": (sample_request(set_value("critic.2.bias", math.inf)),
                       "weights hold NaN or inf (e.g. 'critic.2.bias')"),
        "wrong shape": (sample_request(lambda w: w.update({"actor.0.weight": np.zeros(
            (3, 3), np.float32)})), "1 of the wrong shape or dtype (e.g. 'actor.0.weight')"),
        "float64": (sample_request(lambda w: w.update(
            {"actor.0.bias": w["actor.0.bias"].astype(np.float64)})), "wrong shape or dtype"),
        "unexpected": (sample_request(lambda w: w.update(
            {"x" * 200: np.zeros(1, np.float32)})), "0 missing, 1 unexpected"),
        "negative variance": (sample_request(set_value("obs_var", -1.0)),
                              "weights 'obs_var' must be >= 0"),
        "deep JSON": (sample_request(workload_json=deep_json()),
                      "workload_json is nested too deeply"),
        "long JSON": (sample_request(workload_json=json.dumps({"env_id": "x" * 70_000})),
                      "workload_json is longer than 65536 characters"),
        "huge digits": (sample_request(workload_json='{"num_envs": ' + "9" * 5000 + "}"),
                        "workload_json holds a value that cannot be read"),
        "huge hidden layers": (sample_request(workload_json=json.dumps(
            {**json.loads(CFG.to_json()), "hidden_sizes": [4096, 4096, 4096]})),
            "more than the 20,000,000 a policy may hold"),
        "huge policy": (sample_request(workload_json=huge_json),
                        "more than the 20,000,000 a policy may hold"),
    }
    for case, (request, message) in cases.items():
        code, details = refusal(lambda r=request: stub.Sample(r, metadata=auth(token)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT, (case, code, details)
        assert message in details, (case, details)
        assert "x" * 50 not in details and "[[[" not in details and "999" not in details
    still_serves(runtime, token)


def batch_of(cfg: WorkloadConfig, **arrays: np.ndarray) -> Arrays:
    space = describe(cfg.env_id)
    actions = np.zeros((16, 2), np.int64) if space.discrete \
        else np.zeros((16, 2, space.action_dim), np.float32)
    batch = {
        "obs": np.zeros((16, 2, *space.obs_shape), np.float32), "actions": actions,
        "logp": np.full((16, 2), -0.69, np.float32), "values": np.zeros((16, 2), np.float32),
        "rewards": np.ones((16, 2), np.float32), "bootstrap": np.zeros((16, 2), np.float32),
        "dones": np.zeros((16, 2), np.bool_), "last_values": np.zeros(2, np.float32),
    }
    batch.update(arrays)
    return batch


def learn_stream(cfg: WorkloadConfig, weights: Arrays, optimizer: Arrays, batch: Arrays,
                 kl_coef: float = 0.0, workload_json: str | None = None
                 ) -> list[pb.LearnChunk]:
    task = LearnTask(cfg, state_hash(weights, optimizer), weights, optimizer, batch, kl_coef, 1)
    chunks = list(serde.learn_task_to_stream(task))
    if workload_json is not None:
        chunks[0].header.workload_json = workload_json
    return chunks


def learned_state(stub: pb_grpc.FunctionStub, token: str, cfg: WorkloadConfig
                  ) -> tuple[Arrays, Arrays]:
    """Weights and Adam moments after one real update (a fresh optimizer has none)."""
    model = ActorCritic(describe(cfg.env_id), cfg.hidden_sizes)
    w, opt = weights_to_arrays(model), optimizer_to_arrays(model, make_optimizer(model, cfg))
    reply = stub.Learn(iter(learn_stream(cfg, w, opt, batch_of(cfg))), metadata=auth(token))
    result = serde.learn_reply_from_proto(reply, 1 << 30)
    assert result.optimizer and all(np.isfinite(a).all() for a in result.weights.values())
    return result.weights, result.optimizer


def edited(arrays: Arrays, edit: Callable[[Arrays], None]) -> Arrays:
    out = dict(arrays)
    edit(out)
    return out


def test_hostile_learn_streams_are_refused_and_the_runtime_keeps_serving(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str) -> None:
    w, opt = learned_state(stub, token, CFG)
    moment = "actor.0.weight/exp_avg"
    f4 = np.float32
    cases: dict[str, tuple[list[pb.LearnChunk], str]] = {
        "NaN kl_coef": (learn_stream(CFG, w, opt, batch_of(CFG), kl_coef=math.nan),
                        "kl_coef must be a finite number >= 0"),
        "inf kl_coef": (learn_stream(CFG, w, opt, batch_of(CFG), kl_coef=math.inf),
                        "kl_coef must be a finite number >= 0"),
        "negative kl_coef": (learn_stream(CFG, w, opt, batch_of(CFG), kl_coef=-1.0),
                             "kl_coef must be a finite number >= 0"),
        "NaN reward": (learn_stream(CFG, w, opt, batch_of(
            CFG, rewards=np.full((16, 2), np.nan, f4))), "batch/rewards holds NaN or inf"),
        "inf observation": (learn_stream(CFG, w, opt, batch_of(
            CFG, obs=np.full((16, 2, 4), -np.inf, f4))), "batch/obs holds NaN or inf"),
        "NaN last value": (learn_stream(CFG, w, opt, batch_of(
            CFG, last_values=np.array([0.0, np.nan], f4))), "batch/last_values holds NaN"),
        "action too large": (learn_stream(CFG, w, opt, batch_of(
            CFG, actions=np.full((16, 2), 2, np.int64))),
            "batch/actions must be in 0..1 (this env has 2 actions)"),
        "negative action": (learn_stream(CFG, w, opt, batch_of(
            CFG, actions=np.full((16, 2), -1, np.int64))), "batch/actions must be in 0..1"),
        "float actions": (learn_stream(CFG, w, opt, batch_of(
            CFG, actions=np.full((16, 2), 0.5, f4))), "batch/actions must be integers"),
        "float dones": (learn_stream(CFG, w, opt, batch_of(
            CFG, dones=np.zeros((16, 2), f4))), "batch/dones must be bool"),
        "NaN weight": (learn_stream(CFG, edited(w, set_value("actor.0.weight", math.nan)), opt,
                                    batch_of(CFG)), "weights hold NaN or inf"),
        "NaN moment": (learn_stream(CFG, w, edited(opt, set_value(moment, math.nan)),
                                    batch_of(CFG)), "optimizer state holds NaN or inf"),
        "wrong-size moment": (learn_stream(CFG, w, edited(opt, lambda o: o.update(
            {moment: np.zeros(3, f4)})), batch_of(CFG)),
            "optimizer state does not fit the policy: 0 unexpected, 0 parameters without "
            "all of exp_avg, exp_avg_sq, step, 1 of the wrong shape or dtype "
            "(e.g. 'actor.0.weight/exp_avg')"),
        "incomplete moments": (learn_stream(CFG, w, edited(opt, lambda o: o.pop(
            "critic.0.bias/exp_avg_sq")), batch_of(CFG)),
            "1 parameters without all of exp_avg, exp_avg_sq, step (e.g. 'critic.0.bias')"),
        "negative step": (learn_stream(CFG, w, edited(opt, set_value(
            "actor.0.bias/step", -5.0, ())), batch_of(CFG)),
            "exp_avg_sq and step must be >= 0"),
        "update diverges": (learn_stream(CFG, w, opt, batch_of(
            CFG, rewards=np.full((16, 2), 3e38, f4))),
            "the update produced NaN or inf weights"),
        "deep JSON": (learn_stream(CFG, w, opt, batch_of(CFG), workload_json=deep_json()),
                      "workload_json is nested too deeply"),
        "decompression bomb": ([learn_stream(CFG, w, opt, batch_of(CFG))[0], *(
            pb.LearnChunk(array=pb.ArrayChunk(
                name="batch/obs", dtype="|u1", shape=[1 << 30] if i == 0 else [],
                offset=i * MiB, data=lz4.block.compress(bytes(MiB), store_size=False),
                compression=pb.COMPRESSION_LZ4, raw_size=MiB)) for i in range(64))],
            f"expand to more than {MAX_EXPANSION} times the bytes it sent"),
    }
    for case, (chunks, message) in cases.items():
        code, details = refusal(lambda c=chunks: stub.Learn(iter(c), metadata=auth(token)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT, (case, code, details)
        assert message in details, (case, details)
    # and a good update still goes through, from the same state
    reply = stub.Learn(iter(learn_stream(CFG, w, opt, batch_of(CFG))), metadata=auth(token))
    assert reply.stats.samples == 32
    still_serves(runtime, token)


def test_box_actions_are_checked_against_the_env(
        runtime: Ready, stub: pb_grpc.FunctionStub, token: str) -> None:
    w, opt = learned_state(stub, token, BOX_CFG)  # a good Box batch passes
    for actions, message in [
        (np.zeros((16, 2), np.float32), "must be floating point shaped (steps, envs, 1)"),
        (np.zeros((16, 2, 3), np.float32), "must be floating point shaped (steps, envs, 1)"),
        (np.zeros((16, 2, 1), np.int64), "must be floating point shaped"),
        (np.full((16, 2, 1), np.nan, np.float32), "batch/actions holds NaN or inf"),
    ]:
        chunks = learn_stream(BOX_CFG, w, opt, batch_of(BOX_CFG, actions=actions))
        code, details = refusal(lambda c=chunks: stub.Learn(iter(c), metadata=auth(token)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and message in details, details
    still_serves(runtime, token)


# ----------------------------------------------------------------------------- a whole run


def test_nan_weights_from_the_learner_stop_the_run_with_its_checkpoint_intact(
        tmp_path: Path) -> None:
    config = tmp_path / "nan.toml"
    config.write_text('[backend.local.faults]\nnan_after = 1\nroles = ["learner"]\n')
    result = kill_resume.deploy(
        tmp_path / "runs", "--backend", "local", "--config", str(config), "--run-name", "nan",
        "--actors", "1", "--num-envs", "2", "--steps-per-env", "32", "--epochs", "1",
        "--target", "1e9", "--max-rounds", "4", timeout=240)
    run_dir = tmp_path / "runs" / "nan"
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Learn on instance" in result.stderr and "NaN or inf" in result.stderr
    assert "the run stopped" in result.stderr and "--resume" in result.stderr
    assert "Traceback" not in result.stderr
    # round 1 was checkpointed; round 2's NaN weights were never used or saved
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert int(checkpoint["round"]) == 1
    assert all(torch.isfinite(t).all() for t in checkpoint["weights"].values())
    assert all(torch.isfinite(t).all() for t in checkpoint["optimizer"].values())
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == 1 and summary["stop_reason"].startswith("error")
