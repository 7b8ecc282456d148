"""The local backend: each instance is a runtime subprocess on 127.0.0.1.

An instance is forked by the run's template process (`localproc.ForkServer`,
`fork_server = true`, the default) or spawned (`localproc.spawn`): either way
its own process group, its secrets on stdin, its port back over a pipe. A
template is recorded under `<runs_root>/<run_id>/forkserver/<pid>.json` with its
driver's pid and start time; it exits when its driver goes, and `find` stops
one whose driver is gone. It is recorded under
`<runs_root>/<run_id>/instances/<instance_id>.json` (0600, in the 0700 run
folder) as its Handle, with its port once known, so `minions gc` and a
resumed driver find it after the driver crashed; a recorded port is used
only when it is the process's own listening socket (`localproc.listens_on`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from minions import rundir
from minions.backend import (
    Backend,
    BackendContext,
    Check,
    Handle,
    InstanceState,
    LaunchSpec,
    Observation,
    PriceSheet,
)
from minions.errors import LaunchError, RunDirectoryError
from minions.localproc import (
    SPAWN_GRACE_S,
    ForkServer,
    PortPipe,
    find_pid,
    interrupts_deferred,
    listens_on,
    process_is,
    process_matches,
    signal_group,
    spawn,
    start_time,
)
from minions_local.config import ACI_LINUX_EAST_US, LocalOptions

log = logging.getLogger("minions.local")
KILL_WAIT_S = 10.0
"""Longest stop waits for a SIGKILLed runtime to be gone before it logs that it is not."""


def _write_json(path: Path, data: dict[str, Any]) -> None:
    rundir.write_private(path, json.dumps(data))


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


class LocalBackend(Backend):
    name = "local"
    observe_interval_s = 0.01  # observing is reading our own pipes and /proc

    def __init__(self, context: BackendContext) -> None:
        super().__init__(context)
        self.options = LocalOptions.from_mapping(context.options)
        self._children: dict[str, subprocess.Popen[bytes]] = {}
        self._port_pipes: dict[str, PortPipe] = {}
        """Our children's port pipes, until each has given its port."""
        self._ports: dict[str, int] = {}
        """Ports learned from the pipes (and recorded)."""
        self._pipes_lock = threading.Lock()
        self._templates: dict[tuple[str, tuple[tuple[str, str], ...]], ForkServer | None] = {}
        """Fork servers by run and the non-MINIONS_ variables of the specs (None: it
        failed, so that run's instances are spawned)."""
        self._templates_lock = threading.Lock()
        if self.options.fork_server and context.run_id and context.run_dir:
            with contextlib.suppress(OSError, RunDirectoryError):  # place() says why, later
                self._template(context.run_id, ())  # a run's driver: start importing now

    # ------------------------------------------------------------------ paths
    def _run_dir(self, run_id: str) -> Path:
        return self.context.runs_root / run_id

    def _record_path(self, run_id: str, instance_id: str) -> Path:
        return self._run_dir(run_id) / "instances" / f"{instance_id}.json"

    def _log_path(self, run_id: str, instance_id: str) -> Path:
        return self._run_dir(run_id) / "logs" / f"{instance_id}.log"

    def _template_record(self, run_id: str, pid: int) -> Path:
        return self._run_dir(run_id) / "forkserver" / f"{pid}.json"

    # ------------------------------------------------------------ fork servers
    def _template(self, run_id: str, extra: tuple[tuple[str, str], ...]) -> ForkServer | None:
        """The run's fork server for specs whose non-MINIONS_ variables are `extra`,
        started on first use; None when it could not start (spawn instead)."""
        key = (run_id, extra)
        with self._templates_lock:
            if key in self._templates:
                return self._templates[key]
            run_dir = rundir.open_run_dir(self._run_dir(run_id))
            record_dir = rundir.private_dir(run_dir / "forkserver")
            template: ForkServer | None = None
            try:
                with rundir.open_private(record_dir / "forkserver.log", "ab") as out:
                    template = ForkServer(self.options.python, run_id, dict(extra), out)
            except OSError as exc:
                log.warning("the fork server of run %s could not start (%s): its instances "
                            "are spawned instead", run_id, exc)
            if template is not None:
                _write_json(record_dir / f"{template.pid}.json", {
                    "pid": template.pid, "start_time": template.started,
                    "driver_pid": os.getpid(), "driver_start_time": start_time(os.getpid())})
            self._templates[key] = template
            return template

    def _drop_template(self, key: tuple[str, tuple[tuple[str, str], ...]],
                       template: ForkServer) -> None:
        template.close()
        self._template_record(key[0], template.pid).unlink(missing_ok=True)
        with self._templates_lock:
            if self._templates.get(key) is template:
                self._templates[key] = None

    def _fork(self, spec: LaunchSpec, handle: Handle, out: Any) -> Handle | None:
        """The instance forked by its run's template; None when there is none (spawn)."""
        extra = tuple(sorted((k, v) for k, v in spec.environment.items()
                             if not k.startswith("MINIONS_")))
        template = self._template(spec.run_id, extra)
        if template is None:
            return None
        try:
            forked = template.fork(handle.instance_id, spec.environment, spec.secrets, out,
                                   self.options.host)
        except OSError as exc:
            log.warning("the fork server of run %s failed (%s): its instances are spawned "
                        "instead", spec.run_id, exc)
            self._drop_template((spec.run_id, extra), template)
            return None
        handle = dataclasses.replace(
            handle, private={"pid": forked.pid, "start_time": forked.start_time})
        with self._pipes_lock:
            self._port_pipes[handle.instance_id] = forked.port_pipe
        return handle

    # ------------------------------------------------------------------ verbs
    def price_sheet(self) -> PriceSheet:
        return ACI_LINUX_EAST_US

    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        started: list[Handle] = []
        try:
            for spec in specs:
                started.append(self._start(spec))
        except OSError as exc:
            self.stop(started)
            raise LaunchError(f"could not start a local runtime process: {exc}") from exc
        return started

    def _start(self, spec: LaunchSpec) -> Handle:
        instance_id = f"{spec.role}-{uuid.uuid4().hex[:10]}"
        record = self._record_path(spec.run_id, instance_id)
        log_path = self._log_path(spec.run_id, instance_id)
        rundir.open_run_dir(self._run_dir(spec.run_id))
        rundir.private_dir(record.parent)
        rundir.private_dir(log_path.parent)
        handle = Handle(instance_id, spec.run_id, spec.role, spec.resources, time.time(),
                        spec.expires_at)
        # recorded before the process exists: a driver killed between the two writes
        # leaves a record that find() resolves by the process's command line
        _write_json(record, handle.to_record())
        with interrupts_deferred():  # a Ctrl-C lands after the child has its secrets
            return self._spawn(spec, handle, record, log_path)

    def _spawn(self, spec: LaunchSpec, handle: Handle, record: Path, log_path: Path) -> Handle:
        try:
            with rundir.open_private(log_path, "ab") as out:
                forked = self._fork(spec, handle, out) if self.options.fork_server else None
                if forked is not None:
                    _write_json(record, forked.to_record())
                    return forked
                spawned = spawn(self.options.python, handle.instance_id, spec.environment,
                                spec.secrets, out, self.options.host)
        except OSError:
            record.unlink(missing_ok=True)
            raise
        handle = dataclasses.replace(handle, private={"pid": spawned.proc.pid})
        with self._pipes_lock:
            self._children[handle.instance_id] = spawned.proc
            self._port_pipes[handle.instance_id] = spawned.port_pipe
        _write_json(record, handle.to_record())
        return handle

    def _death(self, handle: Handle) -> str | None:
        """Why the instance's process is gone, with the tail of its log; None if alive."""
        proc = self._children.get(handle.instance_id)
        pid = int(handle.private["pid"])
        code = proc.poll() if proc is not None else None
        if code is None and (proc is not None or self._alive(handle)):
            return None
        try:
            tail = self._log_path(handle.run_id, handle.instance_id).read_text()[-1500:]
        except OSError:
            tail = ""
        return (f"local runtime {handle.instance_id} (pid {pid}) exited"
                f"{f' with code {code}' if code is not None else ''}; its log ends:\n{tail}")

    @staticmethod
    def _alive(handle: Handle) -> bool:
        """A forked runtime is its pid with its start time (until it rewrote its command
        line it carries its template's); a spawned one, its pid running its command line."""
        pid = int(handle.private["pid"])
        if "start_time" in handle.private:
            return process_is(pid, handle.private["start_time"])
        return process_matches(pid, handle.instance_id)

    def observe(self, handles: Sequence[Handle]) -> list[Observation]:
        return [self._observe(h) for h in handles]

    def _observe(self, handle: Handle) -> Observation:
        death = self._death(handle)
        if death:
            return Observation(InstanceState.STOPPED, reason=death)
        try:
            port = self._port(handle)
        except LaunchError as exc:  # an exit closes the pipe: say why it exited, if it did
            limit = time.monotonic() + 2.0
            while not death and time.monotonic() < limit:
                time.sleep(0.02)
                death = self._death(handle)
            return Observation(InstanceState.STOPPED if death else InstanceState.FAILED,
                               reason=death or str(exc))
        if port is None:
            return Observation(InstanceState.PENDING)
        return Observation(InstanceState.RUNNING, f"{self.options.host}:{port}")

    def _port(self, handle: Handle) -> int | None:
        """The port the runtime bound: from its pipe (ours), or from its record (one an
        earlier driver started) once that is the process's own listening socket."""
        iid = handle.instance_id
        with self._pipes_lock:
            if iid in self._ports:
                return self._ports[iid]
            pipe = self._port_pipes.get(iid)
            if pipe is not None:
                port = pipe.read_port(iid)
                if port is None:
                    return None
                self._ports[iid] = port
                del self._port_pipes[iid]
                pipe.close()
        if pipe is not None:
            record = self._record_path(handle.run_id, iid)
            data = _read_json(record)
            if data is not None:  # gone when it was stopped meanwhile
                _write_json(record, {**data, "port": port})
            return port
        data = _read_json(self._record_path(handle.run_id, iid)) or {}
        if data.get("port") is None:
            return None
        return self._recorded_port(handle, data["port"])

    def _recorded_port(self, handle: Handle, port: object) -> int:
        """A port from a record, once it is the process's own listening socket."""
        pid = int(handle.private["pid"])
        if not isinstance(port, int) or not listens_on(pid, port):
            raise LaunchError(
                f"the record of local runtime {handle.instance_id} says port {port!r}, but its "
                f"process {pid} does not listen there: the record was changed by someone else. "
                f"Check who can write {self._run_dir(handle.run_id)}, then remove the "
                "instance (`minions gc`)")
        return port

    def stop(self, handles: Sequence[Handle]) -> None:
        live = [h for h in handles if self._signal(h, signal.SIGTERM)]
        live = self._wait_for_death(live, self.options.terminate_grace_s)
        for handle in live:
            self._signal(handle, signal.SIGKILL)
        # a SIGKILLed process still takes a moment to go, longer on a loaded machine; a
        # forked one is not ours to reap (no proc.wait below): stop returns once it is gone
        for handle in self._wait_for_death(live, KILL_WAIT_S):
            log.warning("local runtime %s (pid %s) outlived SIGKILL by %.0f s",
                        handle.instance_id, handle.private["pid"], KILL_WAIT_S)
        for handle in handles:
            with self._pipes_lock:
                proc = self._children.pop(handle.instance_id, None)
                pipe = self._port_pipes.pop(handle.instance_id, None)
                self._ports.pop(handle.instance_id, None)
            if proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=5.0)
            if pipe is not None:
                pipe.close()
            self._record_path(handle.run_id, handle.instance_id).unlink(missing_ok=True)

    def close(self) -> None:
        """Close our pipes and stop our fork servers (never the instances they forked)."""
        with self._pipes_lock:
            pipes, self._port_pipes = list(self._port_pipes.values()), {}
        for pipe in pipes:
            pipe.close()
        with self._templates_lock:
            templates, self._templates = dict(self._templates), {}
        for key, template in templates.items():
            if template is not None:
                template.close()
                self._template_record(key[0], template.pid).unlink(missing_ok=True)

    def _wait_for_death(self, live: list[Handle], seconds: float) -> list[Handle]:
        """The handles still alive after waiting up to `seconds` for them to exit."""
        deadline = time.monotonic() + seconds
        while live and time.monotonic() < deadline:
            live = [h for h in live if not self._death(h)]
            if live:
                time.sleep(0.02)
        return live

    def _signal(self, handle: Handle, sig: signal.Signals) -> bool:
        return not self._death(handle) and signal_group(int(handle.private["pid"]), sig)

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
                                f"reinstall it into {sys.executable}: pip install "
                                "--force-reinstall minions minions-local (or `pip install -e . "
                                "-e backends/local` from a source checkout)"))
        return checks

    def find(self, run_id: str | None = None) -> list[Handle]:
        root = self.context.runs_root
        pattern = f"{run_id}/instances/*.json" if run_id else "*/instances/*.json"
        found = []
        trusted: dict[Path, bool] = {}
        for record in sorted(root.glob(pattern)):
            if not trusted.setdefault(record.parent, self._trusted(record.parent)):
                continue
            data = _read_json(record)
            try:
                handle = Handle.from_record(data or {})
            except (KeyError, TypeError, ValueError):
                continue
            if handle.private.get("pid") is None:  # its driver died (or was interrupted)
                pid = find_pid(handle.instance_id, handle.requested_at)
                if pid is None:
                    if time.time() - handle.requested_at > SPAWN_GRACE_S:
                        record.unlink(missing_ok=True)  # it never started
                    continue
                handle = dataclasses.replace(handle, private={"pid": pid})
            if self._death(handle):
                record.unlink(missing_ok=True)  # a stale record of a process long gone
                continue
            found.append(handle)
        self._stop_orphaned_templates(run_id)
        return found

    def _stop_orphaned_templates(self, run_id: str | None) -> None:
        """Stop the fork servers whose driver is gone (each exits by itself when its
        driver dies; this is for one that could not), and drop stale records."""
        root = self.context.runs_root
        for record in sorted(root.glob(f"{run_id or '*'}/forkserver/*.json")):
            if not self._trusted(record.parent):
                continue
            data = _read_json(record) or {}
            pid = data.get("pid")
            if not isinstance(pid, int) or not process_is(pid, data.get("start_time")):
                record.unlink(missing_ok=True)
                continue
            driver = data.get("driver_pid")
            if isinstance(driver, int) and process_is(driver, data.get("driver_start_time")):
                continue  # its driver is alive: that driver's to stop
            signal_group(pid, signal.SIGKILL)
            record.unlink(missing_ok=True)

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
