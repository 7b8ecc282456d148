"""The Ray backend: each instance is a Ray actor that serves the minions runtime.

Placement is Ray's: an actor asks for the function's resources (`num_cpus` =
vCPUs, `num_gpus`, `memory` in bytes) and Ray puts it on a node that has
them. The runtime runs inside the actor process (minions_ray.actor) and
binds the node's IP on a free port; the address is asked of the actor through
one ObjectRef per handle, read with `ray.wait(timeout=0)`, so `observe`
never blocks.

Names: every actor is a named actor in the namespace of `[backend.ray]`
(default "minions"), named RUN_ID/INSTANCE_ID/EXPIRES_AT, so `find` lists a
run's instances from the cluster itself (`ray.util.list_named_actors`) after
its driver is gone, and `Handle.private` holds the namespace and name `stop`
looks the actor up by. Actors are `lifetime="detached"`: a non-detached
actor dies with its driver, silently, at a moment the ledger never sees;
detached, it lives until `stop`, its own idle or lifetime limit, or
`minions gc`, and every one of those is billed.

With no address the backend starts an embedded Ray on 127.0.0.1 (its own
temporary folder, no dashboard) at first use and shuts it down at `close()`.
Its temporary folder and the driver's pid are recorded in the run folder
(`ray-embedded.json`, 0600) before Ray starts; a driver killed with SIGKILL
takes its GCS and raylet with it (Ray fate-shares them) but leaves agent
processes behind, so `find` stops every process of a recorded embedded Ray
whose driver is dead (minions_ray.procs) and removes its folder: nothing of
a crashed run keeps running.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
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
    Resources,
)
from minions.errors import LaunchError, MinionsError, RunDirectoryError
from minions_ray import procs
from minions_ray.actor import RuntimeActor, versions
from minions_ray.config import EMBEDDED_CPUS, RayOptions

log = logging.getLogger("minions.ray")

EMBEDDED_RECORD = "ray-embedded.json"
OBJECT_STORE_BYTES = 128 * 2**20
"""The embedded Ray's object store: functions pass nothing through it (their data is
gRPC), so the minimum Ray allows, not 30% of the machine's memory."""
ACTOR_THREADS = 4
"""Concurrent method calls per actor: address, wait_stopped, versions, from several drivers."""
STOP_WAIT_S = 10.0
"""How long `stop` waits for Ray to have removed a killed actor's name."""
FIND_RECORD_TIMEOUT_S = 2.0


class BackendUnavailable(MinionsError):
    """The Ray cluster cannot be reached."""


def _ray() -> Any:
    import ray

    return ray


def _loopback_only() -> None:
    """Make this process and the Ray it starts use 127.0.0.1 for every address.

    Ray takes the node's IP from its default route unless clusters are "disabled"
    (the Windows/macOS switch): then it is loopback. Set before Ray starts its
    processes (they inherit it), and in the already imported constants.
    """
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


def _actor_name(handle: Handle) -> str:
    return f"{handle.run_id}/{handle.instance_id}/{int(handle.expires_at or 0)}"


def _parse_name(name: str) -> tuple[str, str, float | None] | None:
    """(run_id, instance_id, expires_at) of an actor name this backend gave; None else."""
    parts = name.split("/")
    if len(parts) != 3 or not parts[2].isdigit():
        return None
    return parts[0], parts[1], float(parts[2]) or None


def _tail(exc: BaseException) -> str:
    return str(exc)[-1500:]


class RayBackend(Backend):
    name = "ray"
    serves_public = True
    """A cluster's nodes talk over its network: the runtime binds the node's IP, with TLS."""
    observe_interval_s = 0.05  # ray.wait(timeout=0) on refs the driver holds

    def __init__(self, context: BackendContext) -> None:
        super().__init__(context)
        self.options = RayOptions.from_mapping(context.options)
        self._lock = threading.RLock()
        self._connected = False
        self._owns_ray = False
        self._temp_dir: str | None = None
        self._record: Path | None = None
        self._refs: dict[str, tuple[Any, Any]] = {}
        """Per instance id: the ObjectRefs of its address() and wait_stopped() calls."""
        self._actor_cls: Any = None
        self._placed: dict[str, Handle] = {}
        self._closing = threading.Event()
        self._keeper: threading.Thread | None = None
        """The handles this backend placed, as placed (find gives them back whole)."""

    # ------------------------------------------------------------- connection
    def _embedded_record_path(self) -> Path:
        ctx = self.context
        if ctx.run_dir is not None:
            return ctx.run_dir / EMBEDDED_RECORD
        if ctx.run_id:
            return ctx.runs_root / ctx.run_id / EMBEDDED_RECORD
        return ctx.runs_root / f".ray-{os.getpid()}" / EMBEDDED_RECORD

    def _connect(self) -> Any:
        """Ray, connected: joined to the configured cluster, or an embedded one started."""
        ray = _ray()
        with self._lock:
            if self._connected:
                return ray
            if ray.is_initialized():  # this process already holds a Ray (a test's cluster)
                self._connected = True
                return ray
            if self.options.embedded:
                self._start_embedded(ray)
            else:
                try:
                    ray.init(address=self.options.address, namespace=self.options.namespace,
                             log_to_driver=False, logging_level=logging.WARNING)
                except (ConnectionError, RuntimeError, ValueError) as exc:
                    raise BackendUnavailable(
                        f"cannot join the Ray cluster at {self.options.address!r}: {exc}; "
                        "check [backend.ray] address (\"auto\" on a cluster node, or "
                        "ray://HEAD:10001) and that the cluster is up (`ray status`)") from exc
                self._owns_ray = True
            self._connected = True
            return ray

    def _start_embedded(self, ray: Any) -> None:
        _loopback_only()
        record = self._embedded_record_path()
        if record.parent.parent == self.context.runs_root:
            rundir.open_run_dir(record.parent)
        # short: Ray's unix socket paths under it must stay below ~107 characters
        self._temp_dir = tempfile.mkdtemp(prefix="minions-ray-", dir="/tmp")
        data: dict[str, Any] = {"driver_pid": os.getpid(),
                                "driver_started": procs.start_time(os.getpid()),
                                "temp_dir": self._temp_dir}
        rundir.write_private(record, json.dumps(data))  # before Ray starts: a kill is covered
        self._record = record
        started = threading.Event()
        failed: list[BaseException] = []

        def keeper() -> None:
            try:
                ray.init(address="local", _node_ip_address="127.0.0.1",
                         include_dashboard=False, _temp_dir=self._temp_dir,
                         num_cpus=self.options.num_cpus or EMBEDDED_CPUS,
                         object_store_memory=OBJECT_STORE_BYTES,
                         namespace=self.options.namespace, log_to_driver=False,
                         logging_level=logging.WARNING)
            except BaseException as exc:
                failed.append(exc)
                return
            finally:
                started.set()
            self._closing.wait()

        # Ray fate-shares its GCS and raylet with the *thread* that starts them
        # (PR_SET_PDEATHSIG): started from a short-lived thread of the core, they would
        # die with it mid-run. This thread lives until close().
        self._keeper = threading.Thread(target=keeper, name="ray-embedded", daemon=True)
        self._keeper.start()
        started.wait()
        if failed:
            exc = failed[0]
            self._remove_embedded()
            raise BackendUnavailable(f"could not start an embedded Ray: {exc}; run "
                                     "`minions doctor --backend ray`") from exc
        self._owns_ray = True
        data["gcs_address"] = ray.get_runtime_context().gcs_address
        rundir.write_private(record, json.dumps(data))

    def _remove_embedded(self) -> None:
        if self._temp_dir:
            procs.stop_cluster(self._temp_dir)
            shutil.rmtree(self._temp_dir, ignore_errors=True)
        if self._record is not None:
            self._record.unlink(missing_ok=True)
            if self._record.parent.name.startswith(".ray-"):
                with contextlib.suppress(OSError):
                    self._record.parent.rmdir()
        self._temp_dir = self._record = None

    def _sweep_dead_embedded(self, run_id: str | None) -> None:
        """Stop what is left of embedded Rays whose drivers died (see the module doc)."""
        root = self.context.runs_root
        pattern = f"{run_id}/{EMBEDDED_RECORD}" if run_id else f"*/{EMBEDDED_RECORD}"
        for record in sorted(root.glob(pattern)):
            if record == self._record:
                continue
            try:
                rundir.check_private(record.parent)
                data = json.loads(record.read_text())
                pid, temp_dir = int(data["driver_pid"]), str(data["temp_dir"])
            except (RunDirectoryError, OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("skipping the embedded Ray record %s: %s", record, exc)
                continue
            if procs.alive(pid, data.get("driver_started")):
                continue  # its driver runs: it shuts its own Ray down
            if not temp_dir.startswith(tempfile.gettempdir() + "/minions-ray-"):
                log.warning("skipping %s: %r is not an embedded Ray's folder", record, temp_dir)
                continue
            stopped = procs.stop_cluster(temp_dir)
            log.warning("removed the embedded Ray of a dead driver (pid %d): %d process(es) "
                        "of %s", pid, len(stopped), temp_dir)
            shutil.rmtree(temp_dir, ignore_errors=True)
            record.unlink(missing_ok=True)
            if record.parent.name.startswith(".ray-"):
                with contextlib.suppress(OSError):
                    record.parent.rmdir()

    def _remote_class(self) -> Any:
        if self._actor_cls is None:
            self._actor_cls = _ray().remote(RuntimeActor)
        return self._actor_cls

    # ------------------------------------------------------------------ verbs
    def price_sheet(self) -> PriceSheet:
        return self.options.price_sheet()

    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        self._connect()
        cls = self._remote_class()
        started: list[Handle] = []
        try:
            for spec in specs:
                handle = Handle(f"{spec.role}-{uuid.uuid4().hex[:10]}", spec.run_id,
                                spec.role, spec.resources, time.time(), spec.expires_at)
                name = _actor_name(handle)
                handle = Handle(handle.instance_id, handle.run_id, handle.role,
                                handle.resources, handle.requested_at, handle.expires_at,
                                {"namespace": self.options.namespace, "name": name})
                actor = cls.options(
                    name=name, namespace=self.options.namespace, lifetime="detached",
                    num_cpus=spec.resources.vcpus, num_gpus=spec.resources.gpus,
                    memory=int(spec.resources.memory_gb * 2**30),
                    max_concurrency=ACTOR_THREADS, max_restarts=0,
                ).remote(dict(spec.environment), dict(spec.secrets), handle.instance_id)
                with self._lock:
                    self._refs[handle.instance_id] = (actor.address.remote(),
                                                      actor.wait_stopped.remote())
                    self._placed[handle.instance_id] = handle
                started.append(handle)
        except Exception as exc:  # a name taken, a resource Ray cannot express
            self.stop(started)
            raise LaunchError(f"Ray could not create a runtime actor: {exc}") from exc
        return started

    def _refs_of(self, ray: Any, handle: Handle) -> tuple[Any, Any] | None:
        """The handle's ObjectRefs; for one another driver placed, asked of its actor
        once. None when the actor is gone."""
        with self._lock:
            refs = self._refs.get(handle.instance_id)
        if refs is not None:
            return refs
        try:
            actor = ray.get_actor(handle.private["name"], namespace=handle.private["namespace"])
        except (ValueError, KeyError):
            return None
        refs = (actor.address.remote(), actor.wait_stopped.remote())
        with self._lock:
            return self._refs.setdefault(handle.instance_id, refs)

    def observe(self, handles: Sequence[Handle]) -> list[Observation]:
        if not handles:
            return []
        with self._lock:
            connected = self._connected
        if not connected and self.options.embedded:
            gone = Observation(InstanceState.STOPPED, reason="its embedded Ray is gone "
                               "(it ran in the driver that placed it)")
            return [gone for _ in handles]
        ray = self._connect()
        refs = [self._refs_of(ray, h) for h in handles]
        flat = [r for pair in refs if pair is not None for r in pair]
        ready = set(ray.wait(flat, num_returns=len(flat), timeout=0)[0]) if flat else set()
        out = []
        for pair in refs:
            if pair is None:
                out.append(Observation(InstanceState.STOPPED, reason="its Ray actor is gone"))
                continue
            address_ref, stopped_ref = pair
            if stopped_ref in ready:
                try:
                    reason = f"its runtime stopped: {ray.get(stopped_ref, timeout=1)}"
                except Exception as exc:
                    reason = f"its Ray actor died: {_tail(exc)}"
                out.append(Observation(InstanceState.STOPPED, reason=reason))
            elif address_ref in ready:
                try:
                    out.append(Observation(InstanceState.RUNNING,
                                           str(ray.get(address_ref, timeout=1))))
                except Exception as exc:
                    out.append(Observation(InstanceState.STOPPED,
                                           reason=f"its Ray actor died: {_tail(exc)}"))
            else:
                out.append(Observation(InstanceState.PENDING))
        return out

    def stop(self, handles: Sequence[Handle]) -> None:
        if not handles:
            return
        with self._lock:
            connected = self._connected
        if not connected and self.options.embedded:
            return  # an embedded Ray of another driver: gone with it, or swept by find
        ray = self._connect()
        killed = []
        for handle in handles:
            try:
                actor = ray.get_actor(handle.private["name"],
                                      namespace=handle.private["namespace"])
            except (ValueError, KeyError):
                continue  # already gone
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)
                killed.append(handle)
        deadline = time.monotonic() + STOP_WAIT_S
        for handle in killed:
            while time.monotonic() < deadline:
                try:
                    ray.get_actor(handle.private["name"], namespace=handle.private["namespace"])
                except ValueError:
                    break
                time.sleep(0.02)

    def find(self, run_id: str | None = None) -> list[Handle]:
        self._sweep_dead_embedded(run_id)
        with self._lock:
            connected = self._connected
        if not connected and self.options.embedded:
            return []  # an embedded Ray we have not started holds nothing yet
        ray = self._connect()
        ns = self.options.namespace
        found: list[tuple[str, tuple[str, str, float | None]]] = []
        for entry in ray.util.list_named_actors(all_namespaces=True):
            parsed = _parse_name(entry["name"]) if entry["namespace"] == ns else None
            if parsed and (run_id is None or parsed[0] == run_id):
                found.append((entry["name"], parsed))
        return [self._found_handle(name, *parsed) for name, parsed in found]

    def _found_handle(self, name: str, run_id: str, instance_id: str,
                      expires_at: float | None) -> Handle:
        """Ours as placed; another driver's from its name: what gc and a resumed driver
        need (the ledger, not the handle, holds what it is billed for)."""
        with self._lock:
            placed = self._placed.get(instance_id)
        if placed is not None:
            return placed
        role = instance_id.split("-", 1)[0]
        return Handle(instance_id, run_id, role, Resources(0.0, 0.0), time.time(), expires_at,
                      {"namespace": self.options.namespace, "name": name})

    # --------------------------------------------------------------- the rest
    def doctor(self) -> list[Check]:
        checks = [Check("price sheet", True, self.price_sheet().name)]
        where = self.options.address or "an embedded Ray on 127.0.0.1"
        try:
            ray = self._connect()
        except MinionsError as exc:
            return [*checks, Check("cluster", False, str(exc),
                                   "start the cluster, or leave [backend.ray] address unset "
                                   "for an embedded Ray")]
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        checks.append(Check("cluster", True, f"{where}: {len(nodes)} node(s) alive"))
        cpus = ray.available_resources().get("CPU", 0.0)
        checks.append(Check("resources", cpus >= 1, f"{cpus:g} CPU(s) free of "
                            f"{ray.cluster_resources().get('CPU', 0.0):g}",
                            "add nodes, or stop what holds the cluster's CPUs"))
        mine = versions()
        try:
            theirs = ray.get(ray.remote(num_cpus=0)(versions).remote(), timeout=120)
        except Exception as exc:
            checks.append(Check("worker versions", False, f"a task on the cluster failed: "
                                f"{_tail(exc)}", "pip install minions minions-ray on every "
                                "node, in the Python the cluster runs"))
            return checks
        differ = {k: (mine[k], theirs.get(k)) for k in mine if theirs.get(k) != mine[k]}
        checks.append(Check(
            "worker versions", not differ,
            ", ".join(f"{k} {v}" for k, v in theirs.items()) if not differ else
            "; ".join(f"{k}: driver {a}, workers {b}" for k, (a, b) in differ.items()),
            "install the driver's Python, minions and ray versions on the cluster's nodes"))
        return checks

    def close(self) -> None:
        with self._lock:
            if self._owns_ray:
                with contextlib.suppress(Exception):
                    _ray().shutdown()
                self._owns_ray = False
            self._closing.set()
            if self._keeper is not None:
                self._keeper.join(timeout=5.0)
                self._keeper = None
            self._connected = False
            self._refs.clear()
            if self._temp_dir or self._record:
                self._remove_embedded()
