"""numpy arrays <-> protobuf `ArrayChunk`s, with limits.

This module and the two gRPC edges (minions.client, minions.runtime.server)
are the only users of the generated stubs. Arrays travel as raw bytes with
their dtype and shape, split into chunks of at most `chunk_bytes`; the
receiving side checks every chunk against an allow-list of dtypes and
explicit size limits (`minions.wire`, shared with both gRPC edges) before it
allocates anything.

uint8 and bool arrays of at least `COMPRESS_MIN_BYTES` (Atari frames) are
LZ4-compressed chunk by chunk, where that saves at least a tenth of the
bytes: compressing and decompressing 173 MB of stacked frames costs less
than streaming them raw (bench/overheads.py, part c). A compressed chunk
declares its raw size; the reader checks that size against the array and
its limits before it decompresses, and refuses data that would not
decompress to exactly that size (so a decompression bomb costs nothing).
What a message may make the reader hold grows with what it sent: its
chunks may decompress to at most MAX_EXPANSION (128) times their bytes,
and an array's buffer is allocated only once the bytes received pay for
it, so declaring a 4 GiB array reserves nothing.
Stacked frames (steps, envs, K, H, W) go as each frame once
(minions.workload.framestack), a quarter of the bytes to compress.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import lz4.block
import numpy as np

from minions.config import WorkloadConfig
from minions.errors import WireError
from minions.protocol import (
    LearnResult,
    LearnStats,
    LearnTask,
    SampleResult,
    SampleStats,
    SampleTask,
)
from minions.v1 import function_pb2 as pb
from minions.wire import (
    CHUNK_BYTES,
    EXPANSION_ALLOWANCE,
    MAX_ARRAY_DIMS,
    MAX_ARRAYS,
    MAX_BATCH_BYTES,
    MAX_CHUNK_RAW_BYTES,
    MAX_ENV_STATE_BYTES,
    MAX_EXPANSION,
    MAX_NAME_CHARS,
    MAX_WORKLOAD_JSON,
)
from minions.workload import framestack

WEIGHTS_PREFIX, OPTIMIZER_PREFIX, BATCH_PREFIX = "w/", "opt/", "batch/"
"""How a message's arrays are named: policy weights, optimizer state, batch."""

ALLOWED_DTYPES = frozenset(
    {"<f2", "<f4", "<f8", "|i1", "<i2", "<i4", "<i8", "|u1", "<u2", "<u4", "<u8", "|b1"}
)
COMPRESSIBLE_DTYPES = frozenset({"|u1", "|b1"})
"""Compressed when large: frames and masks. Float arrays (weights, values)
barely compress with a fast codec, so they go raw."""
COMPRESS_MIN_BYTES = 64 << 10
COMPRESS_KEEP_RATIO = 0.9
"""A compressed chunk is sent only if it is at most this fraction of the raw one."""


def _encode(piece: memoryview, compress: bool) -> tuple[bytes, int]:
    """(data, raw_size): the LZ4 block when it pays, else the raw bytes (raw_size 0)."""
    if compress:
        packed = lz4.block.compress(piece, store_size=False)
        if len(packed) <= COMPRESS_KEEP_RATIO * len(piece):
            return packed, len(piece)
    return bytes(piece), 0


_CODEC_WINDOW = 8
"""Chunks compressed ahead of the one being sent (LZ4 releases the GIL)."""


@functools.cache
def _codec_pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1),
                              thread_name_prefix="minions-lz4")


def array_chunks(
    name: str, array: np.ndarray, chunk_bytes: int = CHUNK_BYTES, compress: bool = True
) -> Iterator[pb.ArrayChunk]:
    """Split one array into chunks; the first carries dtype and shape.

    With `compress`, a large uint8/bool array's chunks are LZ4 blocks where that pays.
    """
    contiguous = np.asarray(array)
    if contiguous.dtype.byteorder == ">":
        contiguous = contiguous.astype(contiguous.dtype.newbyteorder("<"))
    if not contiguous.flags.c_contiguous:
        contiguous = np.ascontiguousarray(contiguous)
    if contiguous.dtype.str not in ALLOWED_DTYPES:
        raise WireError(f"array {name!r} has dtype {contiguous.dtype.str}, not one of the wire's")
    shape = list(np.shape(array))
    if contiguous.nbytes == 0:
        yield pb.ArrayChunk(name=name, dtype=contiguous.dtype.str, shape=shape, offset=0)
        return
    data = contiguous.reshape(-1).view(np.uint8).data
    pack = (compress and contiguous.dtype.str in COMPRESSIBLE_DTYPES
            and contiguous.nbytes >= COMPRESS_MIN_BYTES)
    for offset, (payload, raw_size) in zip(
            range(0, len(data), chunk_bytes), _encoded(data, chunk_bytes, pack), strict=True):
        yield pb.ArrayChunk(
            name=name,
            dtype=contiguous.dtype.str,
            shape=shape if offset == 0 else [],
            offset=offset,
            data=payload,
            compression=pb.COMPRESSION_LZ4 if raw_size else pb.COMPRESSION_NONE,
            raw_size=raw_size,
        )


def _encoded(data: memoryview, chunk_bytes: int, pack: bool) -> Iterator[tuple[bytes, int]]:
    """_encode of each piece in order; compressed on worker threads, a window ahead."""
    pieces = (data[offset : offset + chunk_bytes] for offset in range(0, len(data), chunk_bytes))
    if not pack:
        for piece in pieces:
            yield _encode(piece, False)
        return
    pending: deque[Future[tuple[bytes, int]]] = deque()
    for piece in pieces:
        pending.append(_codec_pool().submit(_encode, piece, True))
        if len(pending) >= _CODEC_WINDOW:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def arrays_to_chunks(
    arrays: Mapping[str, np.ndarray], chunk_bytes: int = CHUNK_BYTES, compress: bool = True
) -> Iterator[pb.ArrayChunk]:
    """Chunks of every array; with `compress`, stacked frames go as their
    framestack encoding (each frame once), and uint8 chunks LZ4-compressed."""
    for name, array in arrays.items():
        parts = None
        if compress and framestack.is_stackable(array) and array.nbytes >= COMPRESS_MIN_BYTES:
            parts = framestack.encode(name, array)
        for part_name, part in (parts or {name: array}).items():
            yield from array_chunks(part_name, part, chunk_bytes, compress)


def chunk_raw_size(chunk: pb.ArrayChunk, room: int, data: bytes | None = None) -> int:
    """How many raw bytes `chunk` holds, refused unless 1..`room` (or an empty array's 0).

    Read from the chunk's declaration, before anything is decompressed. `data` is
    `chunk.data` where the caller has it (each read of the field copies it).
    """
    if chunk.compression == pb.COMPRESSION_NONE:
        if chunk.raw_size:
            raise WireError(f"array {chunk.name!r}: raw_size set on an uncompressed chunk")
        size = len(chunk.data if data is None else data)
    elif chunk.compression == pb.COMPRESSION_LZ4:
        size = chunk.raw_size
        if not 0 < size <= MAX_CHUNK_RAW_BYTES:
            raise WireError(f"array {chunk.name!r}: compressed chunk declares {size} raw bytes "
                            f"(allowed 1..{MAX_CHUNK_RAW_BYTES})")
    else:
        raise WireError(f"array {chunk.name!r}: unknown compression {chunk.compression}")
    if size > room:
        raise WireError(f"array {chunk.name!r}: chunk of {size} raw bytes at offset "
                        f"{chunk.offset}, only {room} left in the array")
    return size


def _decompressed(name: str, offset: int, data: bytes, size: int) -> np.ndarray:
    """An LZ4 block's raw bytes (uint8), which must be exactly its declared `size`."""
    try:
        raw = lz4.block.decompress(data, uncompressed_size=size)
    except lz4.block.LZ4BlockError as exc:
        raise WireError(f"array {name!r}: chunk at offset {offset} does not "
                        f"decompress to its declared {size} bytes ({exc})") from None
    if len(raw) != size:
        raise WireError(f"array {name!r}: chunk at offset {offset} decompressed "
                        f"to {len(raw)} bytes, declared {size}")
    return np.frombuffer(raw, np.uint8)


def _decompress_into(name: str, offset: int, data: bytes, out: np.ndarray) -> None:
    """Decompress an LZ4 block into `out`, which is exactly its declared size."""
    out[:] = _decompressed(name, offset, data, out.size)


def _copy_when_decoded(decoded: Future[np.ndarray], out: np.ndarray) -> None:
    """Copy a decompression's result into `out` once it is there (raising its error).

    Runs on the codec pool, queued after `decoded`: a worker has taken
    `decoded` before this starts, so waiting for it cannot deadlock the pool.
    """
    out[:] = decoded.result()


@dataclasses.dataclass
class _Partial:
    """An array being received, its memory allocated as the bytes arrive.

    Its whole buffer is allocated once the message has sent enough to justify it
    (ArrayAssembler's budget); until then each chunk's bytes are kept as a piece
    of their own (the chunk's data, or its decompression in progress), copied
    into the buffer when it comes. Every byte is copied once either way.
    """

    dtype: np.dtype
    shape: tuple[int, ...]
    nbytes: int
    pieces: list[tuple[int, int, np.ndarray | Future[np.ndarray]]] = dataclasses.field(
        default_factory=list)
    """(offset, size, raw bytes or their decompression) of the chunks before `buffer`."""
    buffer: np.ndarray | None = None
    """The array's raw bytes (uint8, `nbytes` long), once allocated."""
    filled: int = 0


@dataclasses.dataclass
class ArrayAssembler:
    """Rebuilds arrays from chunks, refusing anything malformed or too large.

    Raises WireError naming the array and the problem. Nothing is allocated
    beyond `max_total_bytes`, nor beyond what the chunks received pay for: the
    bytes the chunks decompress to, and the memory the arrays hold, both stay
    within MAX_EXPANSION times the chunk data received (+ EXPANSION_ALLOWANCE).
    A declared size alone allocates nothing: an array's buffer is allocated
    when that budget covers it (after the first chunk or two of a real
    message), its bytes kept chunk by chunk until then. Compressed chunks
    decompress on worker threads while the stream goes on; `finish` waits for
    them (and raises theirs).
    """

    max_total_bytes: int = MAX_BATCH_BYTES
    max_arrays: int = MAX_ARRAYS
    _partial: dict[str, _Partial] = dataclasses.field(default_factory=dict)
    _done: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    _decoding: list[Future[Any]] = dataclasses.field(default_factory=list)
    _total: int = 0
    """Bytes the arrays declared (checked against max_total_bytes)."""
    _received: int = 0
    """Bytes of chunk data received (compressed or not)."""
    _raw: int = 0
    """Raw bytes those chunks hold once decompressed."""
    _memory: int = 0
    """Bytes held: the allocated buffers, and the pieces of arrays without one."""

    def _budget(self) -> int:
        return MAX_EXPANSION * self._received + EXPANSION_ALLOWANCE

    def add(self, chunk: pb.ArrayChunk) -> None:
        name = chunk.name
        if not name:
            raise WireError("array chunk without a name")
        if len(name) > MAX_NAME_CHARS:
            raise WireError(f"an array name is longer than {MAX_NAME_CHARS} characters")
        if name in self._done:
            raise WireError(f"array {name!r} sent twice")
        part = self._partial.get(name)
        if part is None:
            part = self._start(chunk)
        if chunk.dtype and chunk.dtype != part.dtype.str:
            raise WireError(f"array {name!r}: dtype changed mid-stream")
        if chunk.offset != part.filled:
            raise WireError(
                f"array {name!r}: chunk at offset {chunk.offset}, expected {part.filled}")
        data = chunk.data  # read once: each read copies the bytes
        size = chunk_raw_size(chunk, part.nbytes - part.filled, data)
        self._received += len(data)
        self._raw += size
        if part.buffer is None:
            self._memory += size
        if max(self._raw, self._memory) > self._budget():
            raise WireError(f"array {name!r}: the message's chunks expand to more than "
                            f"{MAX_EXPANSION} times the bytes it sent")
        compressed = chunk.compression == pb.COMPRESSION_LZ4
        start, part.filled = part.filled, part.filled + size
        if part.buffer is not None:
            target = part.buffer[start : part.filled]
            if compressed:
                self._decoding.append(_codec_pool().submit(
                    _decompress_into, name, start, data, target))
            else:
                target[:] = np.frombuffer(data, np.uint8)
        elif size:
            part.pieces.append((start, size, _codec_pool().submit(
                _decompressed, name, start, data, size) if compressed
                else np.frombuffer(data, np.uint8)))
        if part.buffer is None and (part.filled == part.nbytes or self._memory - part.filled
                                    + part.nbytes <= self._budget()):
            self._allocate(part)
        if part.filled == part.nbytes:
            assert part.buffer is not None
            self._done[name] = part.buffer.view(part.dtype).reshape(part.shape)
            del self._partial[name]

    def _allocate(self, part: _Partial) -> None:
        """Allocate the array's whole buffer and move the pieces received so far into it."""
        self._memory += part.nbytes - part.filled
        buffer = part.buffer = np.empty(part.nbytes, np.uint8)
        pieces, part.pieces = part.pieces, []
        for offset, size, piece in pieces:
            target = buffer[offset : offset + size]
            if not isinstance(piece, Future):
                target[:] = piece
            elif piece.done():
                target[:] = piece.result()  # raises its WireError
            else:
                self._decoding.append(_codec_pool().submit(_copy_when_decoded, piece, target))

    def _start(self, chunk: pb.ArrayChunk) -> _Partial:
        name = chunk.name
        if chunk.offset != 0:
            raise WireError(f"array {name!r}: first chunk at offset {chunk.offset}, expected 0")
        if chunk.dtype not in ALLOWED_DTYPES:
            raise WireError(f"array {name!r}: dtype {chunk.dtype[:16]!r} is not allowed on "
                            f"the wire")
        if len(chunk.shape) > MAX_ARRAY_DIMS:
            raise WireError(f"array {name!r}: more than {MAX_ARRAY_DIMS} dimensions")
        shape = tuple(int(d) for d in chunk.shape)
        if any(d < 0 for d in shape):
            raise WireError(f"array {name!r}: invalid shape {shape}")
        if len(self._done) + len(self._partial) >= self.max_arrays:
            raise WireError(f"more than {self.max_arrays} arrays in one message")
        dtype = np.dtype(chunk.dtype)
        nbytes = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
        if self._total + nbytes > self.max_total_bytes:
            raise WireError(
                f"array {name!r} of {nbytes} bytes takes the message past its "
                f"{self.max_total_bytes}-byte limit"
            )
        self._total += nbytes
        part = _Partial(dtype=dtype, shape=shape, nbytes=nbytes)
        self._partial[name] = part
        return part

    def finish(self) -> dict[str, np.ndarray]:
        decoding, self._decoding = self._decoding, []
        for future in decoding:
            future.result()  # raises the first chunk's WireError
        if self._partial:
            missing = {n: p.nbytes - p.filled for n, p in list(self._partial.items())[:8]}
            raise WireError(f"stream ended with {len(self._partial)} arrays incomplete "
                            f"(bytes missing: {missing})")
        return self._unstack(self._done)

    def _unstack(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Decode framestack-encoded arrays, their size checked against the limit first."""
        stacked = {n.partition(framestack.SEP)[0] for n in arrays if framestack.SEP in n}
        for name in sorted(stacked):
            if name in arrays:
                raise WireError(f"array {name!r} sent both whole and stacked")
            size = framestack.decoded_size(arrays, name)
            if self._total + size > self.max_total_bytes:
                raise WireError(f"stacked array {name!r} of {size} bytes takes the message "
                                f"past its {self.max_total_bytes}-byte limit")
            self._total += size
            arrays[name] = framestack.decode(arrays, name)
            for part in framestack.PARTS:
                del arrays[f"{name}{framestack.SEP}{part}"]
        return arrays


def assemble(
    chunks: Iterable[pb.ArrayChunk], max_total_bytes: int = MAX_BATCH_BYTES
) -> dict[str, np.ndarray]:
    assembler = ArrayAssembler(max_total_bytes=max_total_bytes)
    for chunk in chunks:
        assembler.add(chunk)
    return assembler.finish()


def content_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """A stable hash of named arrays (names, dtypes, shapes and bytes)."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
        digest.update(array.reshape(-1).view(np.uint8).data)
    return digest.hexdigest()[:32]


def state_hash(weights: Mapping[str, np.ndarray], optimizer: Mapping[str, np.ndarray]) -> str:
    """The hash under which a learner caches (weights, optimizer state)."""
    return content_hash({**prefixed(weights, WEIGHTS_PREFIX),
                         **prefixed(optimizer, OPTIMIZER_PREFIX)})


def prefixed(arrays: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}{name}": array for name, array in arrays.items()}


def unprefixed(arrays: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {name[len(prefix) :]: a for name, a in arrays.items() if name.startswith(prefix)}


def first_non_finite(arrays: Mapping[str, np.ndarray]) -> str | None:
    """The name of the first floating-point array holding a NaN or an infinity, if any."""
    for name, array in arrays.items():
        if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all():
            return name
    return None


# ----------------------------------------------------------------------------- messages


def workload_from_json(text: str) -> WorkloadConfig:
    """The WorkloadConfig a request carries; refused if too long or nested too deeply.

    Errors are fixed messages or the config's own (which name the field): no
    parser text, no request data.
    """
    if len(text) > MAX_WORKLOAD_JSON:
        raise WireError(f"workload_json is longer than {MAX_WORKLOAD_JSON} characters")
    try:
        return WorkloadConfig.from_json(text)
    except RecursionError:
        raise WireError("workload_json is nested too deeply") from None
    except ValueError:  # e.g. an integer of more digits than Python converts
        raise WireError("workload_json holds a value that cannot be read") from None


def sample_request_to_proto(task: SampleTask) -> pb.SampleRequest:
    return pb.SampleRequest(
        workload_json=task.workload.to_json(),
        weights=pb.StateRef(hash=task.weights_hash, cached=task.weights is None),
        weight_arrays=list(arrays_to_chunks(task.weights)) if task.weights is not None else [],
        seed=task.seed, num_envs=task.num_envs, steps_per_env=task.steps_per_env,
        env_state=list(arrays_to_chunks(task.env_state)) if task.env_state else [],
    )


def sample_request_from_proto(request: pb.SampleRequest, max_bytes: int) -> SampleTask:
    weights = None
    if not request.weights.cached:
        weights = assemble(request.weight_arrays, max_bytes)
    env_state = assemble(request.env_state, max_bytes) if request.env_state else None
    return SampleTask(
        workload=workload_from_json(request.workload_json),
        weights_hash=request.weights.hash, weights=weights, seed=request.seed,
        num_envs=request.num_envs, steps_per_env=request.steps_per_env, env_state=env_state,
    )


def sample_result_to_stream(result: SampleResult) -> Iterator[pb.SampleChunk]:
    for chunk in arrays_to_chunks(result.rollout):
        yield pb.SampleChunk(array=chunk)
    for chunk in arrays_to_chunks(result.env_state):
        yield pb.SampleChunk(env_state=chunk)
    s = result.stats
    yield pb.SampleChunk(stats=pb.SampleStats(
        sample_seconds=s.sample_seconds, setup_seconds=s.setup_seconds, env_steps=s.env_steps,
        episode_returns=s.episode_returns, episode_lengths=s.episode_lengths,
    ))


def sample_result_from_stream(stream: Iterable[pb.SampleChunk], max_bytes: int) -> SampleResult:
    assembler = ArrayAssembler(max_total_bytes=max_bytes)
    env_state = ArrayAssembler(max_total_bytes=min(max_bytes, MAX_ENV_STATE_BYTES))
    stats: SampleStats | None = None
    for message in stream:
        if stats is not None:
            raise WireError("Sample stream continued after its stats")
        if message.HasField("array"):
            assembler.add(message.array)
        elif message.HasField("env_state"):
            env_state.add(message.env_state)
        elif message.HasField("stats"):
            s = message.stats
            stats = SampleStats(s.sample_seconds, s.setup_seconds, s.env_steps,
                                list(s.episode_returns), list(s.episode_lengths))
        else:
            raise WireError("empty Sample chunk")
    if stats is None:
        raise WireError("Sample stream ended without its stats")
    return SampleResult(assembler.finish(), stats, env_state.finish())


def learn_task_to_stream(
    task: LearnTask, chunk_bytes: int = CHUNK_BYTES
) -> Iterator[pb.LearnChunk]:
    cached = task.weights is None
    yield pb.LearnChunk(header=pb.LearnHeader(
        workload_json=task.workload.to_json(),
        state=pb.StateRef(hash=task.state_hash, cached=cached),
        kl_coef=task.kl_coef, seed=task.seed,
    ))
    arrays: dict[str, np.ndarray] = {}
    if not cached:
        assert task.weights is not None and task.optimizer is not None
        arrays.update(prefixed(task.weights, WEIGHTS_PREFIX))
        arrays.update(prefixed(task.optimizer, OPTIMIZER_PREFIX))
    arrays.update(prefixed(task.batch, BATCH_PREFIX))
    for chunk in arrays_to_chunks(arrays, chunk_bytes):
        yield pb.LearnChunk(array=chunk)


def learn_task_from_stream(stream: Iterator[pb.LearnChunk], max_bytes: int) -> LearnTask:
    first = next(stream, None)
    if first is None or not first.HasField("header"):
        raise WireError("a Learn stream must start with its header")
    header = first.header
    assembler = ArrayAssembler(max_total_bytes=max_bytes)
    for message in stream:
        if not message.HasField("array"):
            raise WireError("a Learn stream has one header, then arrays only")
        assembler.add(message.array)
    arrays = assembler.finish()
    weights = unprefixed(arrays, WEIGHTS_PREFIX)
    optimizer = unprefixed(arrays, OPTIMIZER_PREFIX)
    if not header.state.cached and not weights:
        raise WireError("Learn without cached state must send the weights")
    return LearnTask(
        workload=workload_from_json(header.workload_json),
        state_hash=header.state.hash,
        weights=None if header.state.cached else weights,
        optimizer=None if header.state.cached else optimizer,
        batch=unprefixed(arrays, BATCH_PREFIX),
        kl_coef=header.kl_coef, seed=header.seed,
    )


def learn_reply_to_proto(result: LearnResult) -> pb.LearnReply:
    arrays = {**prefixed(result.weights, WEIGHTS_PREFIX),
              **prefixed(result.optimizer, OPTIMIZER_PREFIX)}
    return pb.LearnReply(
        state=pb.StateRef(hash=result.state_hash, cached=True),
        arrays=list(arrays_to_chunks(arrays)),
        stats=pb.LearnStats(**dataclasses.asdict(result.stats)),
    )


def learn_reply_from_proto(reply: pb.LearnReply, max_bytes: int) -> LearnResult:
    arrays = assemble(reply.arrays, max_bytes)
    s = reply.stats
    stats = LearnStats(**{f.name: getattr(s, f.name) for f in dataclasses.fields(LearnStats)})
    return LearnResult(reply.state.hash, unprefixed(arrays, WEIGHTS_PREFIX),
                       unprefixed(arrays, OPTIMIZER_PREFIX), stats)
