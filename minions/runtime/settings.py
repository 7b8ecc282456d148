"""Runtime settings, read from MINIONS_* environment variables."""

from __future__ import annotations

import ipaddress
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass

from minions.errors import ConfigError

MiB = 1 << 20


SECRET_VARIABLES = ("MINIONS_TOKEN", "MINIONS_TLS_KEY")
"""Removed from the process environment once read: no env code or child process sees them."""
SECRETS_FD_VARIABLE = "MINIONS_SECRETS_FD"
"""A file descriptor (the local backend: stdin) to read the secrets from as one JSON object,
so they never appear in the process's environment block (/proc/PID/environ)."""


def read_secrets(env: Mapping[str, str]) -> dict[str, str]:
    """The secrets passed on MINIONS_SECRETS_FD, read to its end and closed; {} if unset."""
    raw = env.get(SECRETS_FD_VARIABLE, "")
    if not raw:
        return {}
    try:
        with os.fdopen(int(raw), "rb") as pipe:
            secrets = json.loads(pipe.read(1 << 20))
    except (ValueError, OSError) as exc:
        raise ConfigError(SECRETS_FD_VARIABLE, f"no secrets could be read from fd {raw!r} "
                          f"({type(exc).__name__})", "the backend that starts the runtime "
                          "writes them there as one JSON object") from None
    if not (isinstance(secrets, dict)
            and all(isinstance(k, str) and isinstance(v, str) for k, v in secrets.items())):
        raise ConfigError(SECRETS_FD_VARIABLE, "must carry one JSON object of strings")
    return {k: v for k, v in secrets.items() if k.startswith("MINIONS_")}


@dataclass(frozen=True)
class RuntimeSettings:
    token: str
    """The run's token; every call must carry it (MINIONS_TOKEN)."""
    run_id: str = ""
    instance_id: str = ""
    role: str = "actor"
    """actor, learner or any: which calls this instance serves (MINIONS_ROLE)."""
    host: str = "127.0.0.1"
    """The address to bind (MINIONS_HOST). Anything but loopback needs TLS: a token sent
    in plaintext over a network is a token given away."""
    port: int = 50051
    """0 picks a free port; it is written to MINIONS_PORT_FD and MINIONS_PORT_FILE when set."""
    port_file: str = ""
    port_fd: int = -1
    """A pipe's write end the spawning process passed (MINIONS_PORT_FD): the bound port
    and a newline are written to it, then it is closed. -1: none."""
    threads: int = 1
    """torch threads: the function's CPU share (MINIONS_THREADS)."""
    idle_limit_s: float = 180.0
    max_lifetime_s: float = 7200.0
    max_message_bytes: int = 16 * MiB
    """Largest single gRPC message accepted (a 1 MiB chunk, or a Sample request with weights)."""
    max_reply_bytes: int = 256 * MiB
    """Largest single reply sent (a Learn reply carries weights and optimizer state)."""
    max_batch_bytes: int = 4096 * MiB
    """Largest Learn batch accepted, summed over all its arrays."""
    max_envs: int = 1024
    """Most environments one Sample call may ask for (MINIONS_MAX_ENVS)."""
    max_call_steps: int = 4_000_000
    """Most env steps one Sample call may ask for (MINIONS_MAX_CALL_STEPS)."""
    workers: int = 4
    call_timeout_s: float = 60.0
    """The driver's time limit of one call (MINIONS_CALL_TIMEOUT_S): the server cancels a
    call a few seconds past it, whoever holds it open."""
    stream_idle_s: float = 30.0
    """Longest wait for the next message of a request stream (MINIONS_STREAM_IDLE_S)."""
    faults: str = ""
    """Fault injection plan as JSON (MINIONS_FAULTS, see faults.py); empty: none."""
    env_modules: tuple[str, ...] = ()
    """The env modules calls may name (MINIONS_ENV_MODULES, comma-separated): the driver
    sets the run's; any other is refused before it is imported (workload/envs.py)."""
    env_path: tuple[str, ...] = ()
    """Folders the driver found those modules in (MINIONS_ENV_PATH, os.pathsep-separated),
    searched for their top-level packages only."""
    tls_cert: str = ""
    tls_key: str = ""
    """PEM certificate and key (MINIONS_TLS_CERT / MINIONS_TLS_KEY): serve TLS, not plaintext."""

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> RuntimeSettings:
        env = os.environ if env is None else env
        token = env.get("MINIONS_TOKEN", "")
        if len(token) < 16:
            raise ConfigError("MINIONS_TOKEN", "is missing or shorter than 16 characters",
                              "the driver sets it; a runtime never serves without a token")
        tls_cert, tls_key = env.get("MINIONS_TLS_CERT", ""), env.get("MINIONS_TLS_KEY", "")
        if bool(tls_cert) != bool(tls_key):
            raise ConfigError("MINIONS_TLS_CERT", "and MINIONS_TLS_KEY must be set together",
                              "the driver sets both from the run's certificate")
        host = env.get("MINIONS_HOST", "127.0.0.1")
        if not tls_cert and not is_loopback(host):
            raise ConfigError("MINIONS_HOST", f"{host!r} is not a loopback address and the "
                              "runtime has no TLS certificate",
                              "bind 127.0.0.1, or set MINIONS_TLS_CERT and MINIONS_TLS_KEY")
        role = env.get("MINIONS_ROLE", "actor")
        if role not in ("actor", "learner", "any"):
            raise ConfigError("MINIONS_ROLE", f"{role!r} is not actor, learner or any")

        def number(name: str, default: float, kind: type = float) -> float:
            raw = env.get(name)
            if raw is None or raw == "":
                return default
            try:
                value = kind(raw)
            except ValueError:
                raise ConfigError(name, f"{raw!r} is not a number") from None
            if value < 0:
                raise ConfigError(name, f"{raw!r} must be >= 0")
            return value

        def positive(name: str, default: float) -> float:
            value = number(name, default)
            if value <= 0:
                raise ConfigError(name, f"{value:g} must be > 0")
            return value

        return cls(
            token=token,
            run_id=env.get("MINIONS_RUN_ID", ""),
            instance_id=env.get("MINIONS_INSTANCE_ID", ""),
            role=role,
            host=host,
            port=int(number("MINIONS_PORT", 50051, int)),
            port_file=env.get("MINIONS_PORT_FILE", ""),
            port_fd=int(number("MINIONS_PORT_FD", -1, int)),
            threads=max(1, int(number("MINIONS_THREADS", 1, int))),
            idle_limit_s=number("MINIONS_IDLE_LIMIT_S", 180.0),
            max_lifetime_s=number("MINIONS_MAX_LIFETIME_S", 7200.0),
            max_message_bytes=int(number("MINIONS_MAX_MESSAGE_BYTES", 16 * MiB, int)),
            max_reply_bytes=int(number("MINIONS_MAX_REPLY_BYTES", 256 * MiB, int)),
            max_batch_bytes=int(number("MINIONS_MAX_BATCH_BYTES", 4096 * MiB, int)),
            max_envs=int(number("MINIONS_MAX_ENVS", 1024, int)),
            max_call_steps=int(number("MINIONS_MAX_CALL_STEPS", 4_000_000, int)),
            call_timeout_s=positive("MINIONS_CALL_TIMEOUT_S", 60.0),
            stream_idle_s=positive("MINIONS_STREAM_IDLE_S", 30.0),
            faults=env.get("MINIONS_FAULTS", ""),
            env_modules=tuple(m for m in env.get("MINIONS_ENV_MODULES", "").split(",") if m),
            env_path=tuple(p for p in env.get("MINIONS_ENV_PATH", "").split(os.pathsep) if p),
            tls_cert=tls_cert,
            tls_key=tls_key,
        )


def is_loopback(host: str) -> bool:
    """True for an address that only this machine can reach (an empty host binds all)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
