"""The function runtime as a local process: a public helper for backends that spawn it.

The local backend uses it, and so can any backend whose instances are
processes it starts itself (a process pool, an agent on a VM): `spawn` a
runtime with the core's environment, its secrets on stdin (never in the
environment block) and its port coming back over a pipe (never through a
file someone else could write), `identify` it again after a restart by its
command line (`find_pid`, `process_matches`), check that a port is its own
listening socket (`listens_on`), and signal its process group
(`signal_group`: SIGTERM, then SIGKILL after a grace). `interrupts_deferred`
holds a Ctrl-C back while a child is between its fork and its secrets.

`ForkServer` is the fast path to the same process: a template that imported
torch, gymnasium and gRPC once (`minions.runtime.forkserver`) forks each
runtime on request, over a unix socket that carries its secrets and its
log and port-pipe descriptors; the child is identified by its pid and that
pid's start time (`process_is`), and by the command line it rewrites to a
spawned runtime's.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from minions.backend import platform_environment
from minions.errors import LaunchError

RUNTIME_ARGV = ("-P", "-m", "minions.runtime", "--instance-id")
"""`-P`: the working directory is not put on sys.path, so no module planted there
is imported; the env modules the run names come through MINIONS_ENV_PATH."""


EXEC_GRACE_S = 2.0
"""How long after its record a spawned process may still be between fork and exec."""
SPAWN_GRACE_S = 30.0
"""A record without a pid and without a process is dropped after this long."""


@dataclass
class Spawned:
    """A runtime process just started, and the pipe its port will come over."""

    proc: subprocess.Popen[bytes]
    port_pipe: PortPipe


def runtime_environment(environment: Mapping[str, str], host: str, instance_id: str,
                        port_fd: int) -> dict[str, str]:
    """A runtime's whole environment block: ours without any MINIONS_ variable and with
    one-thread OpenBLAS unless ours sets it (as the fork server's: the runtimes share
    the machine's cores, and a BLAS pool spins on a shared one), then `environment`
    (the core's LaunchSpec.environment), then the platform's settings (secrets on
    stdin, the port on `port_fd`)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_")}
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.update(environment)
    env.update(platform_environment(host, 0, instance_id, port_fd=port_fd, secrets_fd=0))
    return env


def spawn(python: str, instance_id: str, environment: Mapping[str, str],
          secrets: Mapping[str, str], out: IO[bytes], host: str = "127.0.0.1") -> Spawned:
    """Start `python -P -m minions.runtime` for `instance_id` in its own session (a
    Ctrl-C in the driver's terminal does not reach it; a stop reaches all of it),
    with `environment` (the core's LaunchSpec.environment) and the platform's
    listen settings; `secrets` are written to its stdin. Raises OSError."""
    port_read, port_write = os.pipe()
    env = runtime_environment(environment, host, instance_id, port_write)
    try:
        proc = subprocess.Popen(
            [python, *RUNTIME_ARGV, instance_id], env=env, stdin=subprocess.PIPE,
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True, close_fds=True,
            pass_fds=(port_write,))
        assert proc.stdin is not None
        with proc.stdin:  # a few KiB: the pipe's buffer holds them, nothing blocks
            proc.stdin.write(json.dumps(dict(secrets)).encode())
    except OSError:
        os.close(port_read)
        raise
    finally:
        os.close(port_write)  # the child holds it now: its exit is the pipe's EOF
    return Spawned(proc, PortPipe(port_read))


class PortPipe:
    """The read end of the pipe a child writes its port to, read without blocking."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.received = b""

    def read_port(self, instance_id: str) -> int | None:
        """The port once the child has written it; None until then. LaunchError when the
        child closed the pipe first, or wrote something else."""
        while not self.received.endswith(b"\n"):
            ready, _, _ = select.select([self.fd], [], [], 0)
            if not ready:
                return None
            chunk = os.read(self.fd, 64)
            if chunk == b"":
                raise LaunchError(f"local runtime {instance_id} closed its port pipe without "
                                  "writing a port; see its log in the run folder's logs/")
            self.received += chunk
        try:
            port = int(self.received)
        except ValueError:
            port = 0
        if not 0 < port < 65536:
            raise LaunchError(f"local runtime {instance_id} wrote {self.received!r} to its "
                              "port pipe, not a port")
        return port

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)



def find_pid(instance_id: str, requested_at: float) -> int | None:
    """The live runtime process of `instance_id`, found by its command line.

    A process forked in the last EXEC_GRACE_S may still carry its parent's
    command line (fork done, exec not yet): for such a young record, look
    again until the grace has passed.
    """
    while True:
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit() and process_matches(int(proc.name), instance_id):
                return int(proc.name)
        if time.time() - requested_at > EXEC_GRACE_S:
            return None
        time.sleep(0.05)


def process_matches(pid: int, instance_id: str) -> bool:
    """True when `pid` is a live (not zombie) runtime process of `instance_id`."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    state = stat.rpartition(")")[2].split()[0]
    return state != "Z" and instance_id.encode() in cmdline



def start_time(pid: int) -> int | None:
    """When `pid` started (field 22 of /proc/PID/stat, clock ticks since boot); None
    when there is no such process or it is a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return None if fields[0] == "Z" else int(fields[19])


def process_is(pid: int, started: object) -> bool:
    """True when `pid` is live (not a zombie) and is the process that started at
    `started` (its /proc start time): a pid reused by another process never matches."""
    return isinstance(started, int) and start_time(pid) == started


FORKSERVER_MODULE = "minions.runtime.forkserver"
FORK_READY_TIMEOUT_S = 25.0
"""Longest a place() waits for a template still importing before it spawns instead."""
FORK_REPLY_TIMEOUT_S = 10.0
"""Longest a fork request may take (a fork takes milliseconds)."""
ENVIRON_ROOM = 32768
"""Bytes of environment block a template starts with beyond its own, so each child
can rewrite its /proc/PID/environ to its whole runtime environment."""


@dataclass
class Forked:
    """A runtime a fork server just forked: its pid and start time, and its port pipe."""

    pid: int
    start_time: int | None
    port_pipe: PortPipe


class ForkServer:
    """The driver's side of a template process (`python -P -m minions.runtime.forkserver`)
    that forks runtimes on request. It is started with our environment less every
    MINIONS_ variable, plus `extra` (the non-MINIONS_ variables of the specs it serves,
    which may change what an import does) and one-thread OpenBLAS; it exits when this
    process closes its socket or dies, and leaves its children running."""

    def __init__(self, python: str, run_id: str, extra: Mapping[str, str],
                 out: IO[bytes]) -> None:
        self.extra = dict(extra)
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_")}
        env.update(self.extra)
        env["OPENBLAS_NUM_THREADS"] = "1"  # no BLAS thread pool in a process that forks
        env["MINIONS_FORKSERVER_ROOM"] = "x" * ENVIRON_ROOM
        try:
            self.proc = subprocess.Popen(
                [python, "-P", "-m", FORKSERVER_MODULE, "--control-fd", str(theirs.fileno()),
                 "--driver-pid", str(os.getpid()), "--run", run_id, "--room", "x" * 128],
                env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                start_new_session=True, close_fds=True, pass_fds=(theirs.fileno(),))
        except OSError:
            mine.close()
            raise
        finally:
            theirs.close()
        self.sock = mine
        self.started = start_time(self.proc.pid)
        self.ready: bool | None = None
        self.error = ""
        self._lock = threading.Lock()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout_s: float = FORK_READY_TIMEOUT_S) -> bool:
        """True once the template has imported everything and can fork safely; False
        (and `error` says why) if it failed, exited or took longer than `timeout_s`."""
        with self._lock:
            if self.ready is None:
                ready, _, _ = select.select([self.sock], [], [], timeout_s)
                if not ready:
                    self._fail(f"the fork server was not ready within {timeout_s:g} s")
                else:
                    hello = self._receive()
                    self.ready = bool(hello.get("ready"))
                    if not self.ready:
                        self._fail(str(hello.get("error") or "the fork server exited"))
            return bool(self.ready)

    def _fail(self, error: str) -> None:
        self.ready, self.error = False, error
        self.close()

    def _receive(self) -> dict[str, Any]:
        try:
            raw = self.sock.recv(1 << 16)
            message = json.loads(raw) if raw else {}
        except (OSError, ValueError):
            message = {}
        return message if isinstance(message, dict) else {}

    def fork(self, instance_id: str, environment: Mapping[str, str],
             secrets: Mapping[str, str], out: IO[bytes], host: str = "127.0.0.1") -> Forked:
        """Have the template fork the runtime of `instance_id`, exactly as `spawn` would
        start it (the same environment; secrets and descriptors over the socket, never
        an environment block or a command line). Raises OSError when the template
        cannot: the caller spawns instead."""
        if not self.wait_ready():
            raise OSError(self.error)
        port_read, port_write = os.pipe()
        request = {"instance_id": instance_id, "cwd": os.getcwd(),
                   "environment": runtime_environment(environment, host, instance_id, -1),
                   "secrets": dict(secrets)}
        try:
            with self._lock:
                socket.send_fds(self.sock, [json.dumps(request).encode()],
                                [port_write, out.fileno()])
                ready, _, _ = select.select([self.sock], [], [], FORK_REPLY_TIMEOUT_S)
                reply = self._receive() if ready else {"error": "no answer from the fork server"}
        except OSError as exc:
            reply = {"error": f"the fork server is gone ({exc})"}
        finally:
            os.close(port_write)  # the child holds it now: its exit is the pipe's EOF
        pid = reply.get("pid")
        if not isinstance(pid, int):
            os.close(port_read)
            self._fail(str(reply.get("error") or "the fork server exited"))
            raise OSError(self.error)
        started = reply.get("start_time")
        return Forked(pid, started if isinstance(started, int) else None, PortPipe(port_read))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout_s: float = 2.0) -> None:
        """Close our end (the template exits on it; its children do not) and reap it."""
        with contextlib.suppress(OSError):
            self.sock.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            signal_group(self.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=timeout_s)


def signal_group(pid: int, sig: signal.Signals) -> bool:
    """Send `sig` to the process group `pid` leads; False if it is gone."""
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        return False
    return True


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back until the block is done (main thread only: signal
    handlers run there). Between its fork and the write of its secrets a child would
    otherwise be left without them, alive or dead, with a record that names no pid."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[tuple[int, Any]] = []
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, frame: caught.append((signum, frame)))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for signum, frame in caught[:1]:
            handler = previous[signal.Signals(signum)]
            if callable(handler):
                handler(signum, frame)  # the default SIGINT handler raises KeyboardInterrupt



# ----------------------------------------------------------------------------- ports

TCP_LISTEN = "0A"
"""The `st` column of /proc/net/tcp for a socket in LISTEN."""


def socket_inodes(pid: int) -> set[int]:
    """Inodes of the sockets among `pid`'s open files (empty if it cannot be read)."""
    inodes = set()
    try:
        names = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return set()
    for name in names:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{name}")
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:[") and target.endswith("]"):
            inodes.add(int(target[len("socket:["):-1]))
    return inodes


def listening_inodes(pid: int, port: int) -> set[int]:
    """Inodes of the TCP sockets (v4 and v6) listening on `port` in `pid`'s network."""
    found = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) < 10 or fields[3] != TCP_LISTEN:
                continue
            if int(fields[1].rpartition(":")[2], 16) == port:
                found.add(int(fields[9]))
    return found


def listens_on(pid: int, port: int) -> bool:
    """True when a socket listening on TCP `port` is an open file of process `pid`."""
    return bool(listening_inodes(pid, port) & socket_inodes(pid))
