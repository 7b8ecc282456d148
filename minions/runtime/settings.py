"""Runtime settings, read from MINIONS_* environment variables."""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass

from minions import wire
from minions.errors import ConfigError

SECRET_VARIABLES = ("MINIONS_TOKEN", "MINIONS_TLS_KEY", "MINIONS_BOOT_TOKEN")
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
    """The run's token; every call must carry it (MINIONS_TOKEN). Empty in a generic
    runtime, until its Configure call brings it."""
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
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES
    """Largest single gRPC message accepted (a 1 MiB chunk, or a Sample request with weights)."""
    max_reply_bytes: int = wire.MAX_REPLY_BYTES
    """Largest single reply sent (a Learn reply carries weights and optimizer state)."""
    max_batch_bytes: int = wire.MAX_BATCH_BYTES
    """Largest Learn batch accepted, summed over all its arrays."""
    max_envs: int = wire.MAX_ENVS
    """Most environments one Sample call may ask for (MINIONS_MAX_ENVS)."""
    max_call_steps: int = wire.MAX_CALL_STEPS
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
    boot_token: str = ""
    """A generic runtime's one-time token (MINIONS_BOOT_TOKEN, instead of MINIONS_TOKEN):
    it accepts only Configure with it, which brings the run's settings and token."""
    tls_cert: str = ""
    tls_key: str = ""
    """PEM certificate and key (MINIONS_TLS_CERT / MINIONS_TLS_KEY): serve TLS, not plaintext."""

    def to_env(self) -> dict[str, str]:
        """The plain variables for a runtime launched with these settings (see `to_env`)."""
        return to_env(self)

    def secrets(self) -> dict[str, str]:
        return secrets(self)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> RuntimeSettings:
        env = os.environ if env is None else env
        token, boot_token = env.get("MINIONS_TOKEN", ""), env.get("MINIONS_BOOT_TOKEN", "")
        if token and boot_token:
            raise ConfigError("MINIONS_BOOT_TOKEN", "and MINIONS_TOKEN are both set",
                              "a generic runtime gets only the boot token; its run's token "
                              "comes with Configure")
        if len(token or boot_token) < 16:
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
        role = env.get("MINIONS_ROLE", "any" if boot_token else "actor")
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
            max_message_bytes=int(number("MINIONS_MAX_MESSAGE_BYTES", wire.MAX_MESSAGE_BYTES,
                                         int)),
            max_reply_bytes=int(number("MINIONS_MAX_REPLY_BYTES", wire.MAX_REPLY_BYTES, int)),
            max_batch_bytes=int(number("MINIONS_MAX_BATCH_BYTES", wire.MAX_BATCH_BYTES, int)),
            max_envs=int(number("MINIONS_MAX_ENVS", wire.MAX_ENVS, int)),
            max_call_steps=int(number("MINIONS_MAX_CALL_STEPS", wire.MAX_CALL_STEPS, int)),
            call_timeout_s=positive("MINIONS_CALL_TIMEOUT_S", 60.0),
            stream_idle_s=positive("MINIONS_STREAM_IDLE_S", 30.0),
            faults=env.get("MINIONS_FAULTS", ""),
            env_modules=tuple(m for m in env.get("MINIONS_ENV_MODULES", "").split(",") if m),
            env_path=tuple(p for p in env.get("MINIONS_ENV_PATH", "").split(os.pathsep) if p),
            boot_token=boot_token,
            tls_cert=tls_cert,
            tls_key=tls_key,
        )

    def configured(self, variables: Mapping[str, str]) -> RuntimeSettings:
        """The run's settings a generic runtime takes from its Configure call: the
        run's variables, with where it listens and its TLS pair kept as started."""
        unknown = sorted(set(variables) - set(_PLAIN.values()) - {"MINIONS_TOKEN"})
        if unknown:
            raise ConfigError(unknown[0], "cannot be set by Configure",
                              f"send only {', '.join(sorted(_PLAIN.values()))} and MINIONS_TOKEN")
        started = {"MINIONS_HOST": self.host, "MINIONS_TLS_CERT": self.tls_cert,
                   "MINIONS_TLS_KEY": self.tls_key}
        run = RuntimeSettings.from_env({**variables, **started})
        return dataclasses.replace(run, port=self.port, port_file=self.port_file,
                                   port_fd=-1, instance_id=self.instance_id or run.instance_id)


_PLAIN = {
    "run_id": "MINIONS_RUN_ID", "instance_id": "MINIONS_INSTANCE_ID", "role": "MINIONS_ROLE",
    "threads": "MINIONS_THREADS", "idle_limit_s": "MINIONS_IDLE_LIMIT_S",
    "max_lifetime_s": "MINIONS_MAX_LIFETIME_S", "max_message_bytes": "MINIONS_MAX_MESSAGE_BYTES",
    "max_reply_bytes": "MINIONS_MAX_REPLY_BYTES", "max_batch_bytes": "MINIONS_MAX_BATCH_BYTES",
    "max_envs": "MINIONS_MAX_ENVS", "max_call_steps": "MINIONS_MAX_CALL_STEPS",
    "call_timeout_s": "MINIONS_CALL_TIMEOUT_S", "stream_idle_s": "MINIONS_STREAM_IDLE_S",
    "faults": "MINIONS_FAULTS", "env_modules": "MINIONS_ENV_MODULES",
    "env_path": "MINIONS_ENV_PATH",
}
"""The settings the core sends as plain variables (`RuntimeSettings.to_env`). The rest are
secrets (`secrets()`) or the backend's: where the runtime listens (MINIONS_HOST, MINIONS_PORT,
and how it reports a port it picked: MINIONS_PORT_FD, MINIONS_PORT_FILE)."""


def _as_variable(name: str, value: object) -> str:
    if isinstance(value, tuple):
        return (os.pathsep if name == "env_path" else ",").join(value)
    return repr(value) if isinstance(value, float) else str(value)


def to_env(settings: RuntimeSettings) -> dict[str, str]:
    """The plain MINIONS_* variables that make a runtime's `from_env` give back `settings`
    (with `secrets(settings)` and the backend's listen address); empty values are left out."""
    out = {}
    for name, variable in _PLAIN.items():
        text = _as_variable(name, getattr(settings, name))
        if text:
            out[variable] = text
    return out


def secrets(settings: RuntimeSettings) -> dict[str, str]:
    """The secret variables: the token (a generic runtime's boot token), and the TLS pair
    when the runtime serves TLS."""
    out = ({"MINIONS_BOOT_TOKEN": settings.boot_token} if settings.boot_token
           else {"MINIONS_TOKEN": settings.token})
    if settings.tls_cert:
        out |= {"MINIONS_TLS_CERT": settings.tls_cert, "MINIONS_TLS_KEY": settings.tls_key}
    return out


def is_loopback(host: str) -> bool:
    """True for an address that only this machine can reach (an empty host binds all)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
