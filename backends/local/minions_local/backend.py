"""The local backend: each instance is a runtime subprocess on 127.0.0.1.

An instance runs in its own process group (so a Ctrl-C in the driver's
terminal does not reach it, and terminate reaches all of it), picks a free
port itself and writes it to a pipe its driver passed (MINIONS_PORT_FD), never
to a file someone else could write first. It is recorded under
`<runs_root>/<run_id>/instances/<instance_id>.json` (0600, in the 0700 run
folder) with its pid, and its port once known, so `minions gc` and a resumed
driver find it after the driver crashed; a recorded port is used only when
it is the process's own listening socket (`procnet.listens_on`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from minions import rundir
from minions.backend import (
    Backend,
    BackendContext,
    Check,
    Instance,
    InstanceState,
    LaunchSpec,
    PriceSheet,
    Resources,
)
from minions.client import wait_serving
from minions.errors import LaunchError, RunDirectoryError
from minions_local.config import LocalOptions
from minions_local.procnet import listens_on

log = logging.getLogger("minions.local")

RUNTIME_ARGV = ("-P", "-m", "minions.runtime", "--instance-id")
"""`-P`: the working directory is not put on sys.path, so no module planted there
is imported; the env modules the run names come through MINIONS_ENV_PATH."""


def _write_json(path: Path, data: dict[str, Any]) -> None:
    rundir.write_private(path, json.dumps(data))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _find_pid(instance_id: str, requested_at: float) -> int | None:
    """The live runtime process of `instance_id`, found by its command line.

    A process forked in the last EXEC_GRACE_S may still carry its parent's
    command line (fork done, exec not yet): for such a young record, look
    again until the grace has passed.
    """
    while True:
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit() and _process_matches(int(proc.name), instance_id):
                return int(proc.name)
        if time.time() - requested_at > EXEC_GRACE_S:
            return None
        time.sleep(0.05)


def _process_matches(pid: int, instance_id: str) -> bool:
    """True when `pid` is a live (not zombie) runtime process of `instance_id`."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    state = stat.rpartition(")")[2].split()[0]
    return state != "Z" and instance_id.encode() in cmdline


EXEC_GRACE_S = 2.0
"""How long after its record a spawned process may still be between fork and exec."""
SPAWN_GRACE_S = 30.0
"""A record without a pid and without a process is dropped after this long."""


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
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


class LocalBackend(Backend):
    name = "local"

    def __init__(self, context: BackendContext) -> None:
        super().__init__(context)
        self.options = LocalOptions.from_mapping(context.options)
        self._children: dict[str, subprocess.Popen[bytes]] = {}
        self._port_pipes: dict[str, int] = {}
        """Read ends of the pipes our children write their port to, until it is read."""
        self._pipes_lock = threading.Lock()
        self._faulty_launched = 0

    # ------------------------------------------------------------------ paths
    def _run_dir(self, run_id: str) -> Path:
        return self.context.runs_root / run_id

    def _record_path(self, run_id: str, instance_id: str) -> Path:
        return self._run_dir(run_id) / "instances" / f"{instance_id}.json"

    def _log_path(self, run_id: str, instance_id: str) -> Path:
        return self._run_dir(run_id) / "logs" / f"{instance_id}.log"

    # ------------------------------------------------------------------ verbs
    def price_sheet(self) -> PriceSheet:
        return self.options.price_sheet()

    def launch(self, specs: Sequence[LaunchSpec]) -> list[Instance]:
        started: list[Instance] = []
        try:
            for spec in specs:
                started.append(self._start(spec))
        except OSError as exc:
            self.terminate(started)
            raise LaunchError(f"could not start a local runtime process: {exc}") from exc
        return started

    def _start(self, spec: LaunchSpec) -> Instance:
        instance_id = f"{spec.role}-{uuid.uuid4().hex[:10]}"
        record = self._record_path(spec.run_id, instance_id)
        log_path = self._log_path(spec.run_id, instance_id)
        rundir.open_run_dir(self._run_dir(spec.run_id))
        rundir.private_dir(record.parent)
        rundir.private_dir(log_path.parent)
        env = {k: v for k, v in os.environ.items() if not k.startswith("MINIONS_")}
        env.update(spec.environment)
        env["MINIONS_SECRETS_FD"] = "0"  # on stdin: never in the environment block
        env.update({
            "MINIONS_RUN_ID": spec.run_id, "MINIONS_INSTANCE_ID": instance_id,
            "MINIONS_ROLE": spec.role, "MINIONS_HOST": self.options.host, "MINIONS_PORT": "0",
            "MINIONS_THREADS": str(max(1, int(spec.resources.vcpus))),
        })
        if self._gets_faults(spec.role):
            env["MINIONS_FAULTS"] = json.dumps(self.options.faults)
        requested_at = time.time()
        data: dict[str, Any] = {
            "instance_id": instance_id, "run_id": spec.run_id, "role": spec.role,
            "pid": None, "requested_at": requested_at, "expires_at": spec.expires_at,
            "resources": {"vcpus": spec.resources.vcpus, "memory_gb": spec.resources.memory_gb,
                          "gpus": spec.resources.gpus},
        }
        # recorded before the process exists: a driver killed between the two writes
        # leaves a record that list_instances resolves by the process's command line
        _write_json(record, data)
        with _interrupts_deferred():  # a Ctrl-C lands after the child has its secrets
            return self._spawn(spec, instance_id, env, record, log_path, data, requested_at)

    def _spawn(self, spec: LaunchSpec, instance_id: str, env: dict[str, str], record: Path,
               log_path: Path, data: dict[str, Any], requested_at: float) -> Instance:
        port_read, port_write = os.pipe()
        env["MINIONS_PORT_FD"] = str(port_write)
        try:
            with rundir.open_private(log_path, "ab") as out:
                proc = subprocess.Popen(
                    [self.options.python, *RUNTIME_ARGV, instance_id],
                    env=env, stdin=subprocess.PIPE, stdout=out, stderr=subprocess.STDOUT,
                    start_new_session=True, close_fds=True, pass_fds=(port_write,),
                )
            assert proc.stdin is not None
            with proc.stdin:  # a few KiB: the pipe's buffer holds them, nothing blocks
                proc.stdin.write(json.dumps(dict(spec.secrets)).encode())
        except OSError:
            os.close(port_read)
            record.unlink(missing_ok=True)
            raise
        finally:
            os.close(port_write)  # the child holds it now: its exit is the pipe's EOF
        self._children[instance_id] = proc
        with self._pipes_lock:
            self._port_pipes[instance_id] = port_read
        _write_json(record, {**data, "pid": proc.pid})
        return Instance(instance_id, spec.run_id, spec.role, spec.resources,
                        InstanceState.PENDING, requested_at, details={"pid": proc.pid})

    def _gets_faults(self, role: str) -> bool:
        faults = self.options.faults
        if not faults or role not in faults.get("roles", [role]):
            return False
        if self.options.fault_instances == 0:
            return True
        self._faulty_launched += 1
        return self._faulty_launched <= self.options.fault_instances

    def _death(self, instance: Instance) -> str | None:
        """Why the instance's process is gone, with the tail of its log; None if alive."""
        proc = self._children.get(instance.instance_id)
        pid = int(instance.details["pid"])
        code = proc.poll() if proc is not None else None
        if code is None and (proc is not None or _process_matches(pid, instance.instance_id)):
            return None
        try:
            tail = self._log_path(instance.run_id, instance.instance_id).read_text()[-1500:]
        except OSError:
            tail = ""
        return (f"local runtime {instance.instance_id} (pid {pid}) exited"
                f"{f' with code {code}' if code is not None else ''}; its log ends:\n{tail}")

    def wait_ready(self, instance: Instance, timeout_s: float) -> Instance:
        deadline = time.monotonic() + timeout_s
        with self._pipes_lock:  # this thread owns the pipe now: terminate leaves it alone
            pipe = self._port_pipes.pop(instance.instance_id, None)
        if pipe is None:  # started by an earlier driver (--resume): only its record has the port
            address = self._wait_recorded_address(instance, deadline, timeout_s)
        else:
            try:
                port = self._read_port(pipe, instance, deadline, timeout_s)
            finally:
                os.close(pipe)
            address = f"{self.options.host}:{port}"
            record = self._record_path(instance.run_id, instance.instance_id)
            data = _read_json(record)
            if data is not None:  # gone when it was terminated meanwhile
                _write_json(record, {**data, "port": port})
        token = self.context.token or ""
        wait_serving(address, token, max(0.1, deadline - time.monotonic()),
                     alive=lambda: self._death(instance), tls_cert=self.context.tls_cert)
        instance.address = address
        instance.state = InstanceState.RUNNING
        return instance

    def _read_port(self, pipe: int, instance: Instance, deadline: float,
                   timeout_s: float) -> int:
        """The port the child writes to its pipe right after binding."""
        received = b""
        while not received.endswith(b"\n"):
            ready, _, _ = select.select([pipe], [], [], 0.05)
            chunk = os.read(pipe, 64) if ready else None
            if chunk == b"":  # EOF: the child exited (or closed the pipe) before binding
                raise LaunchError(self._death_after_eof(instance))
            if chunk:
                received += chunk
                continue
            death = self._death(instance)
            if death:
                raise LaunchError(death)
            if time.monotonic() > deadline:
                raise LaunchError(f"local runtime {instance.instance_id} did not bind a port "
                                  f"in {timeout_s:g} s")
        try:
            port = int(received)
        except ValueError:
            port = 0
        if not 0 < port < 65536:
            raise LaunchError(f"local runtime {instance.instance_id} wrote {received!r} to its "
                              "port pipe, not a port")
        return port

    def _death_after_eof(self, instance: Instance) -> str:
        limit = time.monotonic() + 5.0
        while time.monotonic() < limit:
            death = self._death(instance)
            if death:
                return death
            time.sleep(0.02)
        return (f"local runtime {instance.instance_id} closed its port pipe without writing a "
                "port; see its log in the run folder's logs/")

    def _wait_recorded_address(self, instance: Instance, deadline: float,
                               timeout_s: float) -> str:
        record = self._record_path(instance.run_id, instance.instance_id)
        while True:
            data = _read_json(record) or {}
            if data.get("port") is not None:
                return self._recorded_address(instance, data["port"])
            death = self._death(instance)
            if death:
                raise LaunchError(death)
            if time.monotonic() > deadline:
                raise LaunchError(f"local runtime {instance.instance_id} (started by another "
                                  f"driver) has no recorded port after {timeout_s:g} s")
            time.sleep(0.05)

    def _recorded_address(self, instance: Instance, port: object) -> str:
        """host:port from a record, once the port is the process's own listening socket."""
        pid = int(instance.details["pid"])
        if not isinstance(port, int) or not listens_on(pid, port):
            raise LaunchError(
                f"the record of local runtime {instance.instance_id} says port {port!r}, but its "
                f"process {pid} does not listen there: the record was changed by someone else. "
                f"Check who can write {self._run_dir(instance.run_id)}, then remove the "
                "instance (`minions gc`)")
        return f"{self.options.host}:{port}"

    def status(self, instance: Instance) -> InstanceState:
        if self._death(instance):
            return InstanceState.STOPPED
        if instance.address is not None:
            return InstanceState.RUNNING
        data = _read_json(self._record_path(instance.run_id, instance.instance_id)) or {}
        return InstanceState.RUNNING if data.get("port") is not None else InstanceState.PENDING

    def terminate(self, instances: Sequence[Instance]) -> None:
        live = [i for i in instances if self._signal(i, signal.SIGTERM)]
        deadline = time.monotonic() + self.options.terminate_grace_s
        while live and time.monotonic() < deadline:
            live = [i for i in live if not self._death(i)]
            if live:
                time.sleep(0.02)
        for instance in live:
            self._signal(instance, signal.SIGKILL)
        for instance in instances:
            proc = self._children.pop(instance.instance_id, None)
            if proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=5.0)
            self._close_pipe(instance.instance_id)
            self._record_path(instance.run_id, instance.instance_id).unlink(missing_ok=True)
            instance.state = InstanceState.STOPPED

    def _close_pipe(self, instance_id: str) -> None:
        """Close the port pipe of an instance no wait_ready is reading."""
        with self._pipes_lock:
            pipe = self._port_pipes.pop(instance_id, None)
        if pipe is not None:
            os.close(pipe)

    def close(self) -> None:
        with self._pipes_lock:
            pipes, self._port_pipes = list(self._port_pipes.values()), {}
        for pipe in pipes:
            os.close(pipe)

    def _signal(self, instance: Instance, sig: signal.Signals) -> bool:
        if self._death(instance):
            return False
        pid = int(instance.details["pid"])
        try:
            os.killpg(pid, sig)  # the runtime leads its own process group
        except ProcessLookupError:
            return False
        return True

    def doctor(self) -> list[Check]:
        checks = [Check("price sheet", True, self.price_sheet().name)]
        root = self.context.runs_root
        try:
            root.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=root):
                pass
            checks.append(Check("runs folder", True, f"{root} is writable"))
        except OSError as exc:
            checks.append(Check("runs folder", False, f"{root}: {exc.strerror}",
                                "pass --runs-root with a folder you can write"))
        probe = subprocess.run([sys.executable, "-c", "import minions.runtime.server"],
                               capture_output=True, text=True, timeout=120)
        if probe.returncode == 0:
            checks.append(Check("function runtime", True, f"{sys.executable} imports it"))
        else:
            last = (probe.stderr.strip().splitlines() or ["no output"])[-1]
            checks.append(Check("function runtime", False, last,
                                "reinstall: pip install -e . -e backends/local"))
        return checks

    def list_instances(self, run_id: str | None = None) -> list[Instance]:
        root = self.context.runs_root
        pattern = f"{run_id}/instances/*.json" if run_id else "*/instances/*.json"
        found = []
        trusted: dict[Path, bool] = {}
        for record in sorted(root.glob(pattern)):
            if not trusted.setdefault(record.parent, self._trusted(record.parent)):
                continue
            data = _read_json(record)
            if data is None:
                continue
            if data.get("pid") is None:  # its driver died (or was interrupted) starting it
                pid = _find_pid(str(data["instance_id"]), float(data["requested_at"]))
                if pid is None:
                    if time.time() - float(data["requested_at"]) > SPAWN_GRACE_S:
                        record.unlink(missing_ok=True)  # it never started
                    continue
                data["pid"] = pid
            res = data.get("resources", {})
            instance = Instance(
                instance_id=str(data["instance_id"]), run_id=str(data["run_id"]),
                role=str(data["role"]),
                resources=Resources(float(res.get("vcpus", 1)), float(res.get("memory_gb", 1)),
                                    int(res.get("gpus", 0))),
                state=InstanceState.PENDING, requested_at=float(data["requested_at"]),
                details={"pid": int(data["pid"]), "expires_at": data.get("expires_at")},
            )
            if self._death(instance):
                record.unlink(missing_ok=True)  # a stale record of a process long gone
                continue
            instance.state = self.status(instance)
            if data.get("port") is not None:
                try:
                    instance.address = self._recorded_address(instance, data["port"])
                except LaunchError as exc:
                    log.warning("%s", exc)  # listed without an address: gc still stops it
            found.append(instance)
        return found

    @staticmethod
    def _trusted(instances_dir: Path) -> bool:
        """Records are read only from run folders no one else can write."""
        try:
            rundir.check_private(instances_dir.parent)
            rundir.check_private(instances_dir)
        except RunDirectoryError as exc:
            log.warning("skipping the instance records in %s: %s", instances_dir, exc)
            return False
        return True
