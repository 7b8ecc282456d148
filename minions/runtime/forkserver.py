"""`python -P -m minions.runtime.forkserver`: a template that forks local runtimes.

A runtime spends about a second of CPU importing torch, gymnasium and gRPC
before it can serve. The local backend starts one template per run (and per
environment that matters at import time), which imports all that once and
then forks one child per instance, on request over a unix socket
(`minions.localproc.ForkServer` is the driver's side). Each child becomes
exactly what `python -P -m minions.runtime --instance-id ID` would be:

- its own session (`os.setsid`): a stop signals its group; a Ctrl-C in the
  driver's terminal does not reach it;
- stdout and stderr on its log file (opened 0600 by the driver, passed as a
  file descriptor), stdin a pipe holding its secrets (`MINIONS_SECRETS_FD=0`),
  its port written to the pipe the driver passed (`MINIONS_PORT_FD`);
- `os.environ` the environment the driver built for it, as `spawn` builds it;
  its /proc/PID/environ and /proc/PID/cmdline rewritten in place to that
  environment and to `python -P -m minions.runtime --instance-id ID`, so
  `ps`, `find_pid`, `process_matches` and `minions gc` see a runtime;
- `-P`: the working directory was never on the template's sys.path.

Fork safety: the template imports modules only. It runs no torch op (no
OpenMP pool), makes no gRPC channel or server, starts OpenBLAS with one
thread, and checks before every fork that it has exactly one thread (Python's
and the kernel's count). It exits when its driver goes (the socket's end is
closed, or it has another parent); its children do not: they live on, as
spawned runtimes do, until stopped, idle or too old.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import json
import os
import select
import signal
import socket
import sys
import threading
import traceback
from collections.abc import Mapping

from minions.localproc import start_time

PRELOAD = ("numpy", "torch", "gymnasium", "grpc", "grpc_health.v1.health",
           "minions.runtime.server", "minions.runtime.__main__", "minions.workload.envs")
"""Imported once, in the template. Not torch._dynamo (1.4-1.6 s): nothing a runtime
runs imports it (minions.workload.flat_adam), and a test holds it to that."""
OPTIONAL = ("mujoco", "ale_py")
"""Imported when installed."""
MAX_REQUEST_BYTES = 1 << 20
REAP_INTERVAL_S = 0.2
SESSION_WAIT_S = 5.0
"""Longest a fork's reply waits for the child to lead its own session: until it does,
a stop's killpg(pid) finds no group and the child would be taken for gone."""
RUNTIME_TITLE = ("-P", "-m", "minions.runtime", "--instance-id")
"""What a child's command line says after its executable (`localproc.RUNTIME_ARGV`)."""


def thread_count() -> int:
    """Threads of this process as the kernel counts them (OpenMP, BLAS and gRPC
    threads included, which `threading` never sees)."""
    return len(os.listdir("/proc/self/task"))


def fork_safe() -> str | None:
    """Why forking now would be unsafe; None when this process has a single thread."""
    if threading.active_count() != 1:
        return f"{threading.active_count()} Python threads are running"
    if thread_count() != 1:
        return f"{thread_count()} threads are running (an OpenMP, BLAS or gRPC pool)"
    return None


def preload() -> None:
    for name in PRELOAD:
        importlib.import_module(name)
    for name in OPTIONAL:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def _stat_fields(pid: int | str = "self") -> list[str]:
    """/proc/PID/stat from field 3 on (index 0 is field 3, the state)."""
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().rpartition(")")[2].split()


def _overwrite(start: int, end: int, data: bytes) -> bool:
    """Write `data` NUL-padded over [start, end) of this process's own memory (its argv
    or environment strings, which nothing reads after start: Python keeps copies)."""
    if start <= 0 or end <= start or len(data) > end - start:
        return False
    ctypes.memmove(start, data.ljust(end - start, b"\0"), end - start)
    return True


def retitle(argv: list[str], environment: Mapping[str, str]) -> tuple[bool, bool]:
    """Make /proc/self/cmdline `argv` and /proc/self/environ `environment` (what a
    spawned runtime shows), each when it fits in the space the template started with.
    Call with the C environment emptied (`os.environ.clear()`): no `environ` entry
    may point into the strings overwritten."""
    fields = _stat_fields()
    arg_start, arg_end, env_start, env_end = (int(f) for f in fields[45:49])
    cmdline = b"".join(a.encode() + b"\0" for a in argv)
    environ = b"".join(f"{k}={v}".encode() + b"\0" for k, v in environment.items())
    return _overwrite(arg_start, arg_end, cmdline), _overwrite(env_start, env_end, environ)


def _child(control: socket.socket, request: Mapping[str, object], port_fd: int,
           log_fd: int, session_fd: int) -> int:
    """In the forked child: become the instance's runtime, serve, return the exit code."""
    os.setsid()
    os.close(session_fd)  # tells the template the group exists
    control.close()
    instance_id = str(request["instance_id"])
    environment = {str(k): str(v) for k, v in dict(request["environment"]).items()}  # type: ignore[call-overload]
    secrets = json.dumps(request["secrets"]).encode()
    for sig in (signal.SIGTERM, signal.SIGCHLD, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    read_end, write_end = os.pipe()  # stdin holds the secrets, as spawn writes them
    os.write(write_end, secrets)     # a few KiB: the pipe's buffer holds them
    os.close(write_end)
    os.dup2(read_end, 0)
    os.close(read_end)
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.close(log_fd)
    environment["MINIONS_PORT_FD"] = str(port_fd)
    environment["MINIONS_SECRETS_FD"] = "0"
    os.environ.clear()
    title_ok, environ_ok = retitle([sys.executable, *RUNTIME_TITLE, instance_id], environment)
    os.environ.update(environment)
    with contextlib.suppress(OSError):
        os.chdir(str(request.get("cwd") or "."))
    sys.argv = [sys.argv[0], "--instance-id", instance_id]
    _reseed()
    from minions.runtime.__main__ import main

    if not (title_ok and environ_ok):
        print(f"minions runtime: forked without room to rewrite its "
              f"{'command line' if not title_ok else 'environment block'}", file=sys.stderr)
    code = main(["--instance-id", instance_id])
    sys.stdout.flush()
    sys.stderr.flush()
    return code


def _reseed() -> None:
    """Fresh random state, as a new process has (Python's `random` reseeds itself)."""
    import numpy as np
    import torch

    np.random.seed()
    torch.seed()


def _fork(control: socket.socket, request: Mapping[str, object], fds: list[int]
          ) -> dict[str, object]:
    port_fd, log_fd = fds
    unsafe = fork_safe()
    if unsafe:
        return {"error": f"the fork server cannot fork safely: {unsafe}"}
    sys.stdout.flush()
    sys.stderr.flush()
    session_r, session_w = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 70
        try:
            os.close(session_r)
            code = _child(control, request, port_fd, log_fd, session_w)
        except BaseException:
            with contextlib.suppress(BaseException):
                traceback.print_exc()
                sys.stderr.flush()
        finally:
            os._exit(code)
    os.close(session_w)
    # EOF once the child has its session (or died): a stop right after this reply (seen
    # on a loaded machine) would otherwise signal a group that is not there yet
    select.select([session_r], [], [], SESSION_WAIT_S)
    os.close(session_r)
    return {"pid": pid, "start_time": start_time(pid)}  # None: gone already (its log says why)


def _reap(children: set[int]) -> None:
    for pid in list(children):
        with contextlib.suppress(ChildProcessError):
            done, _ = os.waitpid(pid, os.WNOHANG)
            if not done:
                continue
        children.discard(pid)


def serve(control: socket.socket, driver_pid: int) -> int:
    """Answer fork requests until the driver goes."""
    children: set[int] = set()
    while True:
        _reap(children)
        if os.getppid() != driver_pid:
            return 0  # the driver died: we were given to another parent
        ready, _, _ = select.select([control], [], [], REAP_INTERVAL_S)
        if not ready:
            continue
        try:
            message, fds, _, _ = socket.recv_fds(control, MAX_REQUEST_BYTES, 2)
        except ConnectionError:
            return 0
        if not message:
            return 0  # the driver closed its end
        try:
            request = json.loads(message)
            if len(fds) != 2 or not isinstance(request, dict):
                raise ValueError("a request is one JSON object and two file descriptors")
            reply = _fork(control, request, fds)
        except (ValueError, KeyError, TypeError, OSError) as exc:
            reply = {"error": f"bad fork request: {exc}"}
        finally:
            for fd in fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
        if isinstance(reply.get("pid"), int):
            children.add(int(reply["pid"]))  # type: ignore[call-overload]
        try:
            control.send(json.dumps(reply).encode())
        except OSError:
            return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minions.runtime.forkserver",
                                     description=__doc__)
    parser.add_argument("--control-fd", type=int, required=True,
                        help="the unix socket (SOCK_SEQPACKET) the driver sends requests on")
    parser.add_argument("--driver-pid", type=int, required=True,
                        help="exit when this process is no longer the parent")
    parser.add_argument("--run", default="", help="names the run, for ps")
    parser.add_argument("--room", default="", help="room for the children's command lines")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its own session; stopped by its driver
    control = socket.socket(fileno=args.control_fd)
    try:
        preload()
        unsafe = fork_safe()
        hello: dict[str, object] = {"ready": unsafe is None, "pid": os.getpid()}
        if unsafe:
            hello["error"] = f"the fork server cannot fork safely after its imports: {unsafe}"
    except Exception as exc:
        traceback.print_exc()
        hello = {"ready": False, "error": f"the fork server's imports failed: {exc!r}"}
    control.send(json.dumps(hello).encode())
    if not hello["ready"]:
        print(f"minions fork server: {hello['error']}", file=sys.stderr)
        return 1
    return serve(control, args.driver_pid)


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
