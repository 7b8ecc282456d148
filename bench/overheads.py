"""Per-part costs of minions on this machine, measured on the real local backend.

Everything here runs the real code: LocalBackend starts real runtime
subprocesses (`python -m minions.runtime`), calls go over real gRPC on
127.0.0.1 with the run's token. Each part prints our figure beside a
reference figure (the numbers we compare against; see bench/README.md).

  a. cold start: LocalBackend.place() of one actor until the core's wait_ready()
     returns (process start, imports, port bind, first SERVING health
     check); repeated --cold-repeats times, median and p90. For scale, the
     same table shows a bare `python -c "import torch, gymnasium"`.
  b. warm invoke: on one ready actor runtime, (1) the standard gRPC health
     Check with the token metadata, in a loop (a ~100-byte round trip:
     request, metadata and reply together), and (2) a Sample call with
     cached weights for the smallest rollout (num_envs=1, steps_per_env=1):
     the least a Sample call can cost. The first Sample (weights sent, env
     built) is shown apart.
  c. transfer: a Learn batch of 65,536 Hopper-v5 timesteps (obs 11 x f4,
     actions 3 x f4, logp/values/rewards f4, dones bool, last_values) in
     minions' real dtypes: 4.52 MB (the reference's 4.7 MB counts dones as
     4-byte floats). Transport only, not PPO: a bench-only gRPC server in a
     subprocess registers two raw methods with
     grpc.method_handlers_generic_handler:
       - /bench.Transfer/Stream (stream-unary): the client sends
         minions.serde.arrays_to_chunks(batch) in 1 MiB chunks, wrapped in
         LearnChunk messages exactly as the Learn call does; the server
         rebuilds the arrays with serde.ArrayAssembler.
       - /bench.Transfer/Unary (unary-unary): the same arrays, one chunk per
         array, in ONE LearnReply message (same bytes, same encoding); the
         server parses it and rebuilds the arrays with serde.assemble.
     Each timing runs from before the client encodes the first chunk (or
     builds the message) to the server's tiny reply arriving, so it covers
     serde encode + send + receive + assemble. Then, on the real Learn path,
     a real learner runtime is sent the same batch through
     FunctionClient.learn (a one-minibatch, one-epoch update of a 64x64
     policy, so PPO stays small): the table shows the call time, the
     learner's receive_seconds (first to last chunk) and call - learn_seconds
     (what the trainer reports as learner_transfer_time).
  d. round breakdown: minions.trainer.Trainer on CartPole-v1 for --rounds
     rounds (default config, target 1e9 so it never stops early); the mean
     of each timing column of metrics.jsonl, round 1 (cold starts) apart
     from the rest.

  e. Atari frames (--parts atari): a Learn batch of 6,144 stacked
     SpaceInvaders frames (8 envs x 768 steps of random play through the
     actor's preprocessing, 4 x 84 x 84 uint8 each, 173 MB) with the rest
     of a batch, streamed to the bench server in raw 1 MiB chunks and as
     serde sends it by default (each frame once, LZ4 chunks), interleaved;
     timed from encode
     to the server having reassembled (and decompressed) every array.

Run it on a quiet machine (each part uses up to all CPUs):

    .venv/bin/python bench/overheads.py --out runs/bench/overheads.json
    .venv/bin/python bench/overheads.py --quick          # few repetitions, a smoke test
    .venv/bin/python bench/overheads.py --parts cold,warm  # only some parts
"""

from __future__ import annotations

import argparse
import contextlib
import json
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from _common import busy_note, fmt_seconds, machine, summarize, table, write_json
from grpc_health.v1 import health_pb2, health_pb2_grpc

from minions import serde
from minions.backend import BackendContext, LaunchSpec, Resources
from minions.client import FunctionClient
from minions.config import WorkloadConfig, load_config
from minions.placement import Credentials, Ready, wait_ready
from minions.protocol import LearnTask, SampleTask
from minions.runtime.settings import RuntimeSettings
from minions.v1 import function_pb2 as pb
from minions.wire import SERVICE_NAME, TOKEN_HEADER, channel_options
from minions_local.backend import LocalBackend

REFERENCE = {
    "cold_start_s": 1.24,       # a Python worker that imports torch and gymnasium
    "rtt_100b_s": 0.85e-3,      # a 100-byte gRPC round trip
    "stream_4p7mb_s": 6.7e-3,   # 4.7 MB streamed in 1 MiB chunks
    "unary_4p7mb_s": 20e-3,     # the same bytes as one unary message
    "atari_6144_raw_stream_s": 0.382,  # 6,144 stacked Atari frames, plain 1 MiB streaming
}
ATARI_STEPS, ATARI_ENVS = 768, 8  # 6,144 stacked frames of 4 x 84 x 84 bytes
PARTS = ("cold", "warm", "transfer", "atari", "round")
ROUND_COLUMNS = ("launch_time", "sample_time", "actor_transfer_time", "learner_acquire_time",
                 "learn_time", "learner_transfer_time", "overhead_time", "round_time")
TRANSFER_STEPS, TRANSFER_ENVS = 2048, 32  # 65,536 timesteps: 4 actors x 8 envs x 2048 steps
BIG = 1 << 30
SERVER_OPTIONS = [("grpc.max_receive_message_length", 512 << 20),
                  ("grpc.max_send_message_length", 512 << 20)]


# ----------------------------------------------------------------------------- helpers


class Instances:
    """Runtime subprocesses on the local backend, all terminated on exit."""

    def __init__(self, runs_root: Path) -> None:
        self.token = secrets.token_urlsafe(32)
        self.run_id = f"bench-{secrets.token_hex(3)}"
        self.backend = LocalBackend(BackendContext(runs_root=runs_root, run_id=self.run_id))
        self.live: list[Ready] = []

    def spec(self, role: str, vcpus: float = 1.0) -> LaunchSpec:
        settings = RuntimeSettings(token=self.token, run_id=self.run_id, role=role,
                                   idle_limit_s=600.0, max_lifetime_s=1800.0)
        return LaunchSpec(
            run_id=self.run_id, role=role, resources=Resources(vcpus, 1.5),
            environment=settings.to_env(), secrets=settings.secrets(),
            expires_at=time.time() + 1800,
        )

    def start(self, role: str, vcpus: float = 1.0) -> tuple[Ready, float, float]:
        """Place one instance and wait until it serves, as the core does:
        (instance, place s, to-ready s)."""
        t0 = time.perf_counter()
        handles = self.backend.place([self.spec(role, vcpus)])
        t1 = time.perf_counter()
        [result] = wait_ready(self.backend, handles, 120.0, Credentials(self.token))
        t2 = time.perf_counter()
        if not isinstance(result, Ready):
            self.backend.stop(handles)
            raise result
        self.live.append(result)
        return result, t1 - t0, t2 - t0

    def stop(self, instance: Ready) -> None:
        self.backend.stop([instance.handle])
        self.live = [i for i in self.live if i.instance_id != instance.instance_id]

    def __enter__(self) -> Instances:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live:
            self.backend.stop([i.handle for i in self.live])
        self.live = []


def row(name: str, s: dict[str, float], ref: float | None = None) -> list[str]:
    ratio = "-" if ref is None else f"{s['median'] / ref:.2f}x"
    return [name, fmt_seconds(s["median"]), fmt_seconds(s["p90"]), str(s["n"]),
            fmt_seconds(ref), ratio]


HEADER = ["", "median", "p90", "n", "reference", "ours/ref"]


# ----------------------------------------------------------------------------- a. cold start


def bench_cold(runs_root: Path, repeats: int) -> dict[str, Any]:
    ready, launch = [], []
    with Instances(runs_root) as inst:
        for _ in range(repeats):
            instance, launched, to_ready = inst.start("actor")
            inst.stop(instance)
            launch.append(launched)
            ready.append(to_ready)
    imports = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import torch, gymnasium"], check=True)
        imports.append(time.perf_counter() - t0)
    out = {"launch_to_ready_s": summarize(ready), "launch_call_s": summarize(launch),
           "bare_import_torch_gymnasium_s": summarize(imports),
           "reference_s": REFERENCE["cold_start_s"]}
    print(table("a. cold start of one actor (LocalBackend.place -> wait_ready)", HEADER, [
        row("place() -> wait_ready() returns", out["launch_to_ready_s"],
            REFERENCE["cold_start_s"]),
        row("  of which place() (Popen)", out["launch_call_s"]),
        row("python -c 'import torch, gymnasium' (to exit)", out["bare_import_torch_gymnasium_s"],
            REFERENCE["cold_start_s"]),
    ]))
    return out


# ----------------------------------------------------------------------------- b. warm invoke


def bench_warm(runs_root: Path, health_calls: int, sample_calls: int) -> dict[str, Any]:
    from minions.workload.envs import describe
    from minions.workload.policy import ActorCritic
    from minions.workload.state import weights_to_arrays

    with Instances(runs_root) as inst:
        instance, _, _ = inst.start("actor")
        assert instance.address is not None
        metadata = ((TOKEN_HEADER, f"Bearer {inst.token}"),)
        request = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
        with grpc.insecure_channel(instance.address, options=channel_options()) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            for _ in range(min(50, health_calls)):
                stub.Check(request, timeout=5.0, metadata=metadata)
            health = []
            reply_bytes = 0
            for _ in range(health_calls):
                t0 = time.perf_counter()
                reply = stub.Check(request, timeout=5.0, metadata=metadata)
                health.append(time.perf_counter() - t0)
                reply_bytes = reply.ByteSize()
        payload = (request.ByteSize() + reply_bytes + len(TOKEN_HEADER) + len(metadata[0][1])
                   + len(":path/grpc.health.v1.Health/Check"))

        workload = WorkloadConfig(num_envs=1, steps_per_env=1)
        weights = weights_to_arrays(ActorCritic(describe(workload.env_id), workload.hidden_sizes))
        whash = serde.content_hash(weights)
        client = FunctionClient(instance.instance_id, instance.address, inst.token, 60.0)
        try:
            def call(seed: int) -> tuple[float, float]:
                task = SampleTask(workload, whash, None, seed, 1, 1)
                result = client.sample(task, weights)
                return (client.last.call_seconds,
                        result.stats.sample_seconds + result.stats.setup_seconds)

            first, _ = call(0)
            first_sent = client.last.bytes_sent
            for i in range(min(10, sample_calls)):
                call(1 + i)
            calls, compute = [], []
            for i in range(sample_calls):
                c, s = call(100 + i)
                calls.append(c)
                compute.append(s)
            cached_sent = client.last.bytes_sent
        finally:
            client.close()
    out = {
        "health_check_s": summarize(health), "health_check_bytes": payload,
        "sample_first_s": first, "sample_first_bytes_sent": first_sent,
        "sample_cached_s": summarize(calls), "sample_cached_bytes_sent": cached_sent,
        "sample_compute_s": summarize(compute),
        "sample_wire_s": summarize([c - s for c, s in zip(calls, compute, strict=True)]),
        "reference_rtt_s": REFERENCE["rtt_100b_s"],
    }
    print(table("b. warm invoke of a ready actor runtime", HEADER, [
        row(f"health Check + token (~{payload} B round trip)", out["health_check_s"],
            REFERENCE["rtt_100b_s"]),
        row(f"Sample, cached weights, 1 env x 1 step ({cached_sent} B sent)",
            out["sample_cached_s"], REFERENCE["rtt_100b_s"]),
        row("  of which reset + 1 step on the actor", out["sample_compute_s"]),
        row("  of which everything else (wire, serde)", out["sample_wire_s"]),
        row(f"first Sample (weights sent: {first_sent:,} B, env built)",
            summarize([first])),
    ]))
    return out


# ----------------------------------------------------------------------------- c. transfer


def hopper_batch(steps: int = TRANSFER_STEPS, envs: int = TRANSFER_ENVS) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    f4 = np.float32
    return {
        "obs": rng.standard_normal((steps, envs, 11), dtype=f4),
        "actions": rng.standard_normal((steps, envs, 3), dtype=f4),
        "logp": rng.standard_normal((steps, envs), dtype=f4),
        "values": rng.standard_normal((steps, envs), dtype=f4),
        "rewards": rng.standard_normal((steps, envs), dtype=f4),
        "bootstrap": np.zeros((steps, envs), f4),  # truncation bootstraps (none here)
        "dones": rng.random((steps, envs)) < 0.01,
        "last_values": rng.standard_normal((envs,), dtype=f4),
    }


def serve_transfer() -> None:
    """The bench-only transport server (run in a subprocess by --transfer-server)."""

    def stream(chunks: Iterator[pb.LearnChunk], context: grpc.ServicerContext
               ) -> pb.ShutdownReply:
        assembler = serde.ArrayAssembler()
        for message in chunks:
            assembler.add(message.array)
        assembler.finish()
        return pb.ShutdownReply()

    def unary(message: pb.LearnReply, context: grpc.ServicerContext) -> pb.ShutdownReply:
        serde.assemble(message.arrays)
        return pb.ShutdownReply()

    handler = grpc.method_handlers_generic_handler("bench.Transfer", {
        "Stream": grpc.stream_unary_rpc_method_handler(
            stream, request_deserializer=pb.LearnChunk.FromString,
            response_serializer=pb.ShutdownReply.SerializeToString),
        "Unary": grpc.unary_unary_rpc_method_handler(
            unary, request_deserializer=pb.LearnReply.FromString,
            response_serializer=pb.ShutdownReply.SerializeToString),
    })
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2), handlers=[handler],
                         options=SERVER_OPTIONS)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    sys.stdin.read()  # serve until the parent closes our stdin
    server.stop(0)


@contextlib.contextmanager
def transfer_server() -> Iterator[grpc.Channel]:
    """The bench-only transfer server in a subprocess, and a channel to it; the server
    stops when its stdin closes."""
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--transfer-server"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        with grpc.insecure_channel(f"127.0.0.1:{port}", options=SERVER_OPTIONS) as channel:
            yield channel
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_transfer(runs_root: Path, repeats: int, learn_repeats: int) -> dict[str, Any]:
    batch = hopper_batch()
    nbytes = sum(a.nbytes for a in batch.values())
    steps = TRANSFER_STEPS * TRANSFER_ENVS
    with transfer_server() as channel:
        send_stream = channel.stream_unary(
            "/bench.Transfer/Stream", request_serializer=pb.LearnChunk.SerializeToString,
            response_deserializer=pb.ShutdownReply.FromString)
        send_unary = channel.unary_unary(
            "/bench.Transfer/Unary", request_serializer=pb.LearnReply.SerializeToString,
            response_deserializer=pb.ShutdownReply.FromString)

        def streamed() -> float:
            t0 = time.perf_counter()
            chunks = (pb.LearnChunk(array=c) for c in serde.arrays_to_chunks(batch))
            send_stream(chunks, timeout=60.0)
            return time.perf_counter() - t0

        def one_message() -> float:
            t0 = time.perf_counter()
            message = pb.LearnReply(arrays=list(serde.arrays_to_chunks(batch, BIG)))
            send_unary(message, timeout=60.0)
            return time.perf_counter() - t0

        n_chunks = sum(1 for _ in serde.arrays_to_chunks(batch))
        wire_stream = sum(pb.LearnChunk(array=c).ByteSize()
                          for c in serde.arrays_to_chunks(batch))
        wire_unary = pb.LearnReply(arrays=list(serde.arrays_to_chunks(batch, BIG))).ByteSize()
        for _ in range(2):
            streamed()
            one_message()
        stream_t, unary_t = [], []
        for _ in range(repeats):  # interleaved, so drifting load hits both alike
            stream_t.append(streamed())
            unary_t.append(one_message())

    encode_t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in serde.arrays_to_chunks(batch):
            pass
        encode_t.append(time.perf_counter() - t0)

    learn = bench_real_learn(runs_root, batch, learn_repeats)
    out = {
        "timesteps": steps, "array_bytes": nbytes, "chunks": n_chunks,
        "wire_bytes_stream": wire_stream, "wire_bytes_unary": wire_unary,
        "stream_s": summarize(stream_t), "unary_s": summarize(unary_t),
        "encode_chunks_s": summarize(encode_t),
        "stream_throughput_MBps": nbytes / 1e6 / summarize(stream_t)["median"],
        "unary_throughput_MBps": nbytes / 1e6 / summarize(unary_t)["median"],
        "real_learn": learn,
        "reference_stream_s": REFERENCE["stream_4p7mb_s"],
        "reference_unary_s": REFERENCE["unary_4p7mb_s"],
    }
    mb = nbytes / 1e6
    rows = [
        row(f"streamed, {n_chunks} x <=1 MiB chunks ({mb:.2f} MB)", out["stream_s"],
            REFERENCE["stream_4p7mb_s"]),
        row(f"one unary message ({mb:.2f} MB)", out["unary_s"], REFERENCE["unary_4p7mb_s"]),
        row("  serde.arrays_to_chunks alone (client encode)", out["encode_chunks_s"]),
    ]
    if learn:
        rows += [
            row(f"real Learn call ({learn['bytes_sent']:,} B sent, state cached)",
                learn["call_s"]),
            row("  learner receive_seconds (first..last chunk)", learn["receive_s"],
                REFERENCE["stream_4p7mb_s"]),
            row("  call - learn_seconds (learner_transfer_time)", learn["transfer_s"]),
            row("  learn_seconds (1 minibatch, 1 epoch)", learn["learn_s"]),
        ]
    print(table(f"c. transfer of {steps:,} Hopper-v5 timesteps to a learner", HEADER, rows))
    print(f"   streamed {out['stream_throughput_MBps']:.0f} MB/s, "
          f"unary {out['unary_throughput_MBps']:.0f} MB/s "
          f"(wire bytes {wire_stream:,} streamed, {wire_unary:,} unary)")
    return out


def bench_real_learn(runs_root: Path, batch: dict[str, np.ndarray], repeats: int
                     ) -> dict[str, Any] | None:
    """The same batch through FunctionClient.learn to a real learner runtime."""
    if repeats <= 0:
        return None
    from minions.workload.envs import describe
    from minions.workload.policy import ActorCritic
    from minions.workload.ppo import make_optimizer
    from minions.workload.state import optimizer_to_arrays, weights_to_arrays

    steps = int(batch["rewards"].size)
    workload = WorkloadConfig(env_id="Hopper-v5", hidden_sizes=(64, 64), epochs=1,
                              minibatch_size=steps)
    model = ActorCritic(describe(workload.env_id), workload.hidden_sizes)
    weights = weights_to_arrays(model)
    optimizer = optimizer_to_arrays(model, make_optimizer(model, workload))
    with Instances(runs_root) as inst:
        instance, _, _ = inst.start("learner", vcpus=2.0)
        assert instance.address is not None
        client = FunctionClient(instance.instance_id, instance.address, inst.token, 120.0)
        calls, receive, learn, transfer = [], [], [], []
        sent = 0
        try:
            state = serde.state_hash(weights, optimizer)
            for i in range(repeats + 1):  # the first call sends the state: not timed
                task = LearnTask(workload, state, None, None, batch, 0.0, seed=i)
                result = client.learn(task, weights, optimizer)
                weights, optimizer, state = result.weights, result.optimizer, result.state_hash
                if i == 0:
                    continue
                call = client.last.call_seconds
                calls.append(call)
                receive.append(result.stats.receive_seconds)
                learn.append(result.stats.learn_seconds)
                transfer.append(call - result.stats.learn_seconds)
                sent = client.last.bytes_sent
        finally:
            client.close()
    return {"call_s": summarize(calls), "receive_s": summarize(receive),
            "learn_s": summarize(learn), "transfer_s": summarize(transfer), "bytes_sent": sent,
            "workload": json.loads(workload.to_json())}


# ----------------------------------------------------------------------------- e. Atari frames


def atari_batch(steps: int = ATARI_STEPS, envs: int = ATARI_ENVS) -> dict[str, np.ndarray]:
    """A Learn batch of real SpaceInvaders frames (random play, the actor's preprocessing)."""
    from minions.workload.envs import make_vector_env

    vec = make_vector_env("ALE/SpaceInvaders-v5", envs)
    vec.action_space.seed(0)
    obs, _ = vec.reset(seed=0)
    frames = np.zeros((steps, *obs.shape), np.uint8)
    for t in range(steps):
        frames[t] = obs
        obs = vec.step(vec.action_space.sample())[0]
    vec.close()
    rng = np.random.default_rng(0)
    f4 = np.float32
    return {
        "obs": frames, "actions": rng.integers(0, 6, (steps, envs)),
        "logp": rng.standard_normal((steps, envs), dtype=f4),
        "values": rng.standard_normal((steps, envs), dtype=f4),
        "rewards": rng.standard_normal((steps, envs), dtype=f4),
        "bootstrap": np.zeros((steps, envs), f4), "dones": rng.random((steps, envs)) < 0.01,
        "last_values": rng.standard_normal((envs,), dtype=f4),
    }


def bench_atari_transfer(repeats: int) -> dict[str, Any]:
    """6,144 stacked frames streamed to a server that reassembles them: raw vs LZ4 chunks."""
    batch = atari_batch()
    nbytes = sum(a.nbytes for a in batch.values())
    with transfer_server() as channel:
        send = channel.stream_unary(
            "/bench.Transfer/Stream", request_serializer=pb.LearnChunk.SerializeToString,
            response_deserializer=pb.ShutdownReply.FromString)

        def streamed(compress: bool) -> float:
            t0 = time.perf_counter()
            send((pb.LearnChunk(array=c)
                  for c in serde.arrays_to_chunks(batch, compress=compress)), timeout=120.0)
            return time.perf_counter() - t0

        wire = {flag: sum(pb.LearnChunk(array=c).ByteSize()
                          for c in serde.arrays_to_chunks(batch, compress=flag))
                for flag in (False, True)}
        streamed(False)
        streamed(True)
        raw_t, lz4_t = [], []
        for _ in range(repeats):  # interleaved, so drifting load hits both alike
            raw_t.append(streamed(False))
            lz4_t.append(streamed(True))
    encode_t, decode_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        chunks = list(serde.arrays_to_chunks(batch))
        t1 = time.perf_counter()
        serde.assemble(chunks)
        decode_t.append(time.perf_counter() - t1)
        encode_t.append(t1 - t0)
    out = {"frames": int(batch["obs"].shape[0] * batch["obs"].shape[1]),
           "array_bytes": nbytes, "wire_bytes_raw": wire[False], "wire_bytes_lz4": wire[True],
           "raw_stream_s": summarize(raw_t), "lz4_stream_s": summarize(lz4_t),
           "lz4_encode_s": summarize(encode_t), "lz4_decode_s": summarize(decode_t),
           "reference_raw_stream_s": REFERENCE["atari_6144_raw_stream_s"]}
    print(table(f"e. {out['frames']:,} stacked SpaceInvaders frames + the rest of the batch "
                f"({nbytes / 1e6:.0f} MB) streamed to a server that reassembles them",
                HEADER, [
        row(f"raw 1 MiB chunks ({wire[False] / 1e6:.0f} MB on the wire)", out["raw_stream_s"],
            REFERENCE["atari_6144_raw_stream_s"]),
        row(f"each frame once + LZ4 ({wire[True] / 1e6:.1f} MB on the wire)", out["lz4_stream_s"],
            REFERENCE["atari_6144_raw_stream_s"]),
        row("  serde.arrays_to_chunks alone (encode)", out["lz4_encode_s"]),
        row("  serde.assemble alone (decode)", out["lz4_decode_s"]),
    ]))
    return out


# ----------------------------------------------------------------------------- d. round breakdown


def bench_rounds(runs_root: Path, rounds: int) -> dict[str, Any]:
    from minions.trainer import Trainer

    config = load_config(run_overrides={"runs_root": str(runs_root), "max_rounds": rounds,
                                        "progress": False, "target": 1e9})
    trainer = Trainer(config)
    t0 = time.perf_counter()
    summary = trainer.run()
    wall = time.perf_counter() - t0
    lines = [json.loads(x) for x in (Path(summary.run_dir) / "metrics.jsonl").read_text()
             .splitlines() if x.strip()]
    first, rest = lines[0], lines[1:]

    def mean(key: str) -> float:
        return float(np.mean([m[key] for m in rest])) if rest else float("nan")

    out: dict[str, Any] = {
        "rounds": len(lines), "wall_s": wall, "env_steps": summary.env_steps,
        "actors": config.run.actors, "num_envs": config.workload.num_envs,
        "steps_per_env": config.workload.steps_per_env,
        "first_round": {k: first[k] for k in ROUND_COLUMNS},
        "later_rounds_mean": {k: mean(k) for k in ROUND_COLUMNS},
        "metrics": lines,
    }
    later_round = out["later_rounds_mean"]["round_time"]
    rows = []
    for key in ROUND_COLUMNS:
        share = (f"{100 * out['later_rounds_mean'][key] / later_round:.0f}%"
                 if rest and later_round > 0 else "-")
        rows.append([key, fmt_seconds(first[key]), fmt_seconds(out["later_rounds_mean"][key]),
                     share])
    per_round = config.run.actors * config.workload.num_envs * config.workload.steps_per_env
    print(table(f"d. per-round time, CartPole-v1, {config.run.actors} actors x "
                f"{config.workload.num_envs} envs x {config.workload.steps_per_env} steps "
                f"({per_round:,} env steps a round)",
                ["metrics.jsonl column", "round 1", f"mean of rounds 2..{len(lines)}",
                 "share"], rows))
    print(f"   {len(lines)} rounds, {summary.env_steps:,} env steps, {wall:.1f} s wall "
          "(Trainer.run, driver already imported)")
    return out


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="few repetitions (a smoke test)")
    parser.add_argument("--parts", default=",".join(PARTS),
                        help=f"comma-separated parts to run, of {','.join(PARTS)}")
    parser.add_argument("--cold-repeats", type=int, default=None, help="default 10 (quick 2)")
    parser.add_argument("--health-calls", type=int, default=None,
                        help="default 2000 (quick 200)")
    parser.add_argument("--sample-calls", type=int, default=None, help="default 200 (quick 20)")
    parser.add_argument("--transfer-repeats", type=int, default=None,
                        help="default 20 (quick 3)")
    parser.add_argument("--learn-repeats", type=int, default=None,
                        help="timed real Learn calls, default 5 (quick 1; 0 skips them)")
    parser.add_argument("--rounds", type=int, default=None, help="training rounds, default 5 "
                        "(quick 2)")
    parser.add_argument("--runs-root", default=None,
                        help="keep run folders (logs, metrics) here; default a temporary folder")
    parser.add_argument("--out", default=None, help="write the results as JSON to this path")
    parser.add_argument("--transfer-server", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.transfer_server:
        serve_transfer()
        return 0

    def pick(value: int | None, full: int, quick: int) -> int:
        return value if value is not None else (quick if args.quick else full)

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {unknown}; choose from {','.join(PARTS)}")
    note = busy_note()
    if note:
        print(note)
    result: dict[str, Any] = {"bench": "overheads", "quick": args.quick, "machine": machine(),
                              "reference": REFERENCE}
    with tempfile.TemporaryDirectory(prefix="minions-bench-") as tmp:
        root = Path(args.runs_root) if args.runs_root else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        if "cold" in parts:
            result["cold"] = bench_cold(root, pick(args.cold_repeats, 10, 2))
            print()
        if "warm" in parts:
            result["warm"] = bench_warm(root, pick(args.health_calls, 2000, 200),
                                        pick(args.sample_calls, 200, 20))
            print()
        if "transfer" in parts:
            result["transfer"] = bench_transfer(root, pick(args.transfer_repeats, 20, 3),
                                                pick(args.learn_repeats, 5, 1))
            print()
        if "atari" in parts:
            result["atari"] = bench_atari_transfer(pick(args.transfer_repeats, 20, 3))
            print()
        if "round" in parts:
            result["round"] = bench_rounds(root, pick(args.rounds, 5, 2))
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
