"""The wire's names and limits, shared by both ends: the driver's client and the runtime.

Both ends import them from here, so a limit one end enforces is the limit
the other end works within: the driver never sends a message the runtime
would refuse for its size, and never asks for a Sample the runtime would
refuse as too big. The runtime's MINIONS_MAX_* variables
(`minions.runtime.settings`) default to these values; a deployment that
raises one on the runtime must raise it for the driver too.

This module imports nothing but the standard library: `minions doctor`,
`minions gc` and every backend import the client, and none of them should
pay for torch, gymnasium or numpy to learn a header name.
"""

from __future__ import annotations

MiB = 1 << 20

SERVICE_NAME = "minions.v1.Function"
"""The gRPC service, and the name its health status is reported under."""
TOKEN_HEADER = "authorization"
"""The metadata key that carries `Bearer <run token>` on every call."""

# ----------------------------------------------------------------------------- messages

MAX_MESSAGE_BYTES = 16 * MiB
"""Largest single message the runtime accepts (a 1 MiB chunk of a Learn stream, or a
Sample request with the weights): the most the driver sends (MINIONS_MAX_MESSAGE_BYTES)."""
MAX_REPLY_BYTES = 256 * MiB
"""Largest single message the runtime sends (a Learn reply carries the weights and the
optimizer state): the most the driver receives (MINIONS_MAX_REPLY_BYTES)."""
MAX_BATCH_BYTES = 4096 * MiB
"""The most bytes one message's arrays may add up to: a Learn batch at the runtime
(MINIONS_MAX_BATCH_BYTES), a Sample rollout or a Learn reply at the driver, so
whatever rollout an actor may send, a learner may take."""

CHUNK_BYTES = 1 * MiB
"""Default payload of one ArrayChunk: 1 MiB streams faster than one large message."""
MAX_CHUNK_RAW_BYTES = 64 * MiB
"""The largest decompressed size one chunk may declare."""
MAX_ARRAYS = 4096
"""The most arrays one message may carry."""
MAX_ARRAY_DIMS = 8
MAX_NAME_CHARS = 256
"""The longest array name accepted (real ones are under 64 characters)."""
MAX_EXPANSION = 128
"""The most bytes a message may make the reader hold per byte of chunk data it has
sent, beyond EXPANSION_ALLOWANCE: both what its chunks decompress to and the memory its
arrays take are refused or deferred past that (`minions.serde.ArrayAssembler`).

LZ4 expands at most ~255x (a run of one byte value). Stacked Atari frames from real
rollouts (random play through the actor's preprocessing, 8 envs, sent as serde sends
them: each frame once, then LZ4) expand far less: a whole message of ALE/Pong-v5
frames, the most compressible game measured, 72-76x (its most compressible 1 MiB chunk
143x); Breakout 60x (166x); MontezumaRevenge, Venture, Skiing, Tennis 21-28x;
SpaceInvaders 17x; Freeway 13x."""
EXPANSION_ALLOWANCE = 16 * MiB
"""Bytes a message may hold beyond MAX_EXPANSION x its data, so a run of very
compressible chunks (black frames) at the start of a message is never refused."""
MAX_ENV_STATE_BYTES = 256 * MiB
"""The most bytes a Sample reply's env states may add up to (an Atari env's is about
100 kB, a MuJoCo env's under 10 kB: 1,024 Atari envs fit)."""
MAX_WORKLOAD_JSON = 64 << 10
"""The longest workload_json accepted (a real one is under 1 kB)."""

# ----------------------------------------------------------------------------- calls

MAX_ENVS = 1024
"""Most environments one Sample call may ask for (MINIONS_MAX_ENVS)."""
MAX_CALL_STEPS = 4_000_000
"""Most env steps (envs x steps per env) one Sample call may ask for
(MINIONS_MAX_CALL_STEPS)."""


def channel_options() -> list[tuple[str, int]]:
    """The driver's gRPC channel options: the message limits seen from its side, and
    gRPC's own retries off."""
    return [
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_receive_message_length", MAX_REPLY_BYTES),
        ("grpc.enable_retries", 0),
    ]


def message_options(max_message_bytes: int = MAX_MESSAGE_BYTES,
                    max_reply_bytes: int = MAX_REPLY_BYTES) -> list[tuple[str, int]]:
    """The runtime's gRPC server options for message sizes (the runtime's settings
    pass theirs; the defaults are the driver's)."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_reply_bytes),
    ]
