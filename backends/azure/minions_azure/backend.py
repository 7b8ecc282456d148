"""The Azure backend: actor functions as ACI container groups, the learner on ACI or ACA.

Each instance is one container group (restart policy Never) with the
runtime's gRPC port on a public IP (or a private IP in a delegated subnet),
the spec's secrets (the run token, the TLS pair) as secure environment
variables, and tags that carry the run id, role and expiry, which is how
`find` sees a run's groups after a driver crash. A GPU learner is a
Container App with external TCP ingress on a serverless GPU workload profile
(`learner_kind = "containerapps"`, aca.py), reached at the FQDN and port ARM
reports for it; it is created, tagged, found and deleted like a group. The
SDK clients are the real
ones; `endpoint`, `ca_bundle` and `static_token` point them at a local ARM
emulator in tests.

`observe` reads one GET per handle, up to OBSERVE_WORKERS at once: ARM's list
of a resource group's container groups leaves out their instance views (the
container's state, exit code and events), and those are what say whether a
function runs or why it stopped. A gone group is STOPPED; a stopped or failed
one says why: ARM's error for its create when this backend placed it (a bad
image: InaccessibleImage), the container's exit code and events, and the tail
of its log. A learner app is observed by one GET of the app (and one of its
latest revision while that is not ready: the revision says whether it failed).

`interrupted` is
always False: ACI gives Spot capacity only to groups without inbound
connectivity (SpotPriorityContainerGroupNotSupportedForInboundConnectivity),
and every function here serves on an inbound port, so nothing is ever Spot.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

from azure.core.exceptions import AzureError, ResourceNotFoundError
from azure.core.polling import LROPoller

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
from minions.errors import BackendError, ConfigError, LaunchError, MinionsError
from minions_azure import aca, aci
from minions_azure.arm import (
    Retrier,
    client_kwargs,
    create_pacer,
    delete_pacer,
    make_credential,
)
from minions_azure.config import AzureOptions
from minions_azure.errors import (
    OPERATION_FAILED,
    error_code,
    explain,
    hint_from_text,
    is_transient,
    launch_error,
)
from minions_azure.prices import aca_gpu_sheet, price_sheet

log = logging.getLogger("minions.azure")
KIND_ACI, KIND_ACA = "aci", "containerapps"
GONE = (InstanceState.STOPPED, InstanceState.FAILED)
DELETE_TIMEOUT_S = 120.0
OBSERVE_WORKERS = 8
"""GETs one `observe` runs at once (ARM allows a subscription some 25 reads a second)."""
FAILURE_WAIT_S = 5.0
"""How long a failed group's create operation is waited for: its error has ARM's code."""


class AzureBackend(Backend):
    name = "azure"
    serves_public = True

    def __init__(self, context: BackendContext) -> None:
        super().__init__(context)
        self.options = AzureOptions.from_mapping(context.options)
        self.retrier = Retrier(self.options)
        self.pacer = create_pacer(self.options)
        """ACI's create limits: per hour and per 5 minutes (arm.ACI_LIMITS_DOC)."""
        self.delete_pacer = delete_pacer(self.options)
        """ACI's delete limits: per hour and per 5 minutes; a delete waits, never fails."""
        self._aci: Any = None
        self._aca: Any = None
        self._observer: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        """Guards the clients, the observer and the map below."""
        self._creates: dict[str, LROPoller[Any]] = {}
        """Create operations of what this backend placed, until they succeed."""

    @property
    def observe_interval_s(self) -> float:  # type: ignore[override]
        """The core polls `observe` as often as a starting group is polled here."""
        return max(0.05, self.options.poll_interval_s)

    @property
    def retries(self) -> int:
        """ARM calls retried after a transient error (429, 5xx, reset) by this backend."""
        return self.retrier.retries

    # ------------------------------------------------------------------ clients
    def _aci_client(self) -> Any:
        with self._lock:
            if self._aci is None:
                from azure.mgmt.containerinstance import ContainerInstanceManagementClient

                self.options.require_target()
                self._aci = ContainerInstanceManagementClient(
                    make_credential(self.options), self.options.subscription_id,
                    **client_kwargs(self.options))
            return self._aci

    def _aca_client(self) -> Any:
        with self._lock:
            if self._aca is None:
                from azure.mgmt.appcontainers import ContainerAppsAPIClient

                self.options.require_target()
                self._aca = ContainerAppsAPIClient(
                    make_credential(self.options), self.options.subscription_id,
                    **client_kwargs(self.options))
            return self._aca

    def _arm(self, what: str, fn: Callable[[], Any]) -> Any:
        return self.retrier.call(what, fn)

    def _uses_apps(self, role: str) -> bool:
        return role == "learner" and self.options.learner_kind == KIND_ACA

    # ------------------------------------------------------------------ prices
    def price_sheet(self) -> PriceSheet:
        return price_sheet()

    def price_sheet_for(self, role: str) -> PriceSheet:
        """A GPU learner runs on Container Apps and is billed at its rates."""
        if self._uses_apps(role):
            return aca_gpu_sheet(self.options)
        return price_sheet()

    # ------------------------------------------------------------------ place
    def place(self, specs: Sequence[LaunchSpec]) -> list[Handle]:
        self.options.require_target()
        self.options.require_image()
        if any(self._uses_apps(spec.role) for spec in specs):
            self.options.require_learner()
        placed: list[Handle] = []
        try:
            for spec in specs:
                placed.append(self._place(spec))
        except (MinionsError, AzureError) as exc:
            self.stop(placed)
            if isinstance(exc, MinionsError):
                raise
            raise launch_error(exc, "creating a container group") from None
        return placed

    def _place(self, spec: LaunchSpec) -> Handle:
        requested_at = round(time.time(), 3)  # as its tag says: a found handle is the same
        if self._uses_apps(spec.role):
            kind = KIND_ACA
            name = aci.group_name(spec.run_id[:12], spec.role)[:aca.NAME_LIMIT]
            # Container Apps runs (and bills) a listed CPU/memory pair: as asked, or the next
            # one up with sizing = round_up
            sized, _ = aca.aca_size(spec.resources, self.options,
                                    f"run.{spec.role}_vcpus / run.{spec.role}_memory_gb")
            spec = replace(spec, resources=sized)
            model: Any = aca.container_app(spec, name, self.options, requested_at)
        else:
            kind = KIND_ACI
            name = aci.group_name(spec.run_id, spec.role)
            # ACI runs (and bills) the size it takes: as asked, or the next one up
            spec = replace(spec, resources=aci.aci_size(
                spec.resources, self.options, f"run.{spec.role}_vcpus / "
                f"run.{spec.role}_memory_gb"))
            model = aci.container_group(spec, name, self.options, requested_at)
        self.pacer.acquire()
        rg = self.options.resource_group
        try:
            if kind == KIND_ACA:
                client = self._aca_client()
                poller = self._arm(f"create app {name}", lambda: (
                    client.container_apps.begin_create_or_update(rg, name, model)))
            else:
                groups = self._aci_client().container_groups
                poller = self._arm(f"create group {name}", lambda: (
                    groups.begin_create_or_update(rg, name, model)))
        except AzureError as exc:
            # a create that failed after ARM took it must not be left behind either
            self._delete(kind, name)
            raise launch_error(exc, f"creating {name}") from None
        with self._lock:
            self._creates[name] = poller
        log.info("requested %s %s for run %s (%s)", kind, name, spec.run_id, spec.role)
        return Handle(name, spec.run_id, spec.role, spec.resources, requested_at,
                      spec.expires_at, {"kind": kind})

    @staticmethod
    def _provisioned(poller: LROPoller[Any], name: str, wait_s: float = 0.0) -> bool:
        """Whether the create finished; raises what it failed with (a transient poll error
        says nothing of the resource, so it only counts as finished)."""
        try:
            poller.result(timeout=wait_s)
        except AzureError as exc:
            if not is_transient(exc):
                raise launch_error(exc, f"provisioning {name}") from None
            log.info("polling %s: %s; reading it instead", name, error_code(exc))
            return True
        return poller.done()

    # ------------------------------------------------------------------ observe
    def observe(self, handles: Sequence[Handle]) -> list[Observation]:
        if len(handles) <= 1:
            return [self._observe(h) for h in handles]
        with self._lock:
            if self._observer is None:
                self._observer = ThreadPoolExecutor(OBSERVE_WORKERS, "azure-observe")
            observer = self._observer
        return list(observer.map(self._observe, handles))

    def _observe(self, handle: Handle) -> Observation:
        if handle.private.get("kind") == KIND_ACA:
            return self._observe_app(handle)
        return self._observe_group(handle)

    def _create_of(self, name: str, exists: bool) -> LROPoller[Any] | None:
        """The create operation of `name` this backend still follows (forgotten once the
        resource is gone)."""
        with self._lock:
            if not exists:
                self._creates.pop(name, None)
                return None
            return self._creates.get(name)

    def _check_create(self, name: str, poller: LROPoller[Any] | None,
                      state: InstanceState) -> None:
        """Raise LaunchError, with ARM's reason, when `name`'s create failed; forget the
        operation once it has succeeded."""
        if poller is None or not (poller.done() or state in GONE):
            return
        # ARM's operation has the reason of a failed create, in its error code
        if self._provisioned(poller, name, FAILURE_WAIT_S if state in GONE else 0.0):
            with self._lock:
                self._creates.pop(name, None)

    def _observe_group(self, handle: Handle) -> Observation:
        name = handle.instance_id
        group = self._get_group(name)
        poller = self._create_of(name, exists=group is not None)
        if group is None:
            return Observation(InstanceState.STOPPED,
                               reason=f"container group {name} is gone (it was deleted)")
        state, why = aci.group_state(group)
        try:
            self._check_create(name, poller, state)
        except LaunchError as exc:
            if OPERATION_FAILED not in str(exc):
                return Observation(InstanceState.FAILED, reason=str(exc))
            # the operation's status said Failed and no more: the group's events say why
            return Observation(InstanceState.FAILED, reason=(
                f"{exc}; container group {name}: {why}{hint_from_text(why)}"))
        if state == InstanceState.RUNNING:
            return Observation(state, aci.group_address(group))
        if state in GONE:
            return Observation(state, reason=f"container group {name}: {why}; its log ends:\n"
                                             f"{self._logs(name)}")
        return Observation(state, reason=f"container group {name}: {why}")

    def _observe_app(self, handle: Handle) -> Observation:
        name = handle.instance_id
        app = self._get_app(name)
        poller = self._create_of(name, exists=app is not None)
        if app is None:
            return Observation(InstanceState.STOPPED,
                               reason=f"GPU learner app {name} is gone (it was deleted)")
        state, why = aca.app_state(app)
        if state == InstanceState.PENDING:   # is its revision failing, or just starting?
            state, why = aca.app_state(app, self._get_revision(app))
        try:
            self._check_create(name, poller, state)
        except LaunchError as exc:
            return Observation(InstanceState.FAILED, reason=f"{exc} (the app: {why})")
        if state == InstanceState.RUNNING:
            return Observation(state, aca.app_address(app))
        fix = (" (if it stays so, check the GPU quota of the Container Apps environment and "
               "that it has a custom VNet: TCP ingress needs one)"
               if state == InstanceState.PENDING else "")
        return Observation(state, reason=f"GPU learner app {name}: {why}{fix}")

    def _get_app(self, name: str) -> Any:
        apps = self._aca_client().container_apps
        try:
            return self._arm(f"get app {name}",
                             lambda: apps.get(self.options.resource_group, name))
        except ResourceNotFoundError:
            return None
        except AzureError as exc:
            raise BackendError(explain(exc, f"reading GPU learner app {name}")) from None

    def _get_revision(self, app: Any) -> Any:
        """The app's latest revision; None when it has none yet or it cannot be read."""
        revision = app.properties.latest_revision_name if app.properties else None
        if not revision:
            return None
        revisions = self._aca_client().container_apps_revisions
        try:
            return self._arm(f"get revision {revision}", lambda: revisions.get_revision(
                self.options.resource_group, app.name, revision))
        except AzureError:
            return None

    def _get_group(self, name: str) -> Any:
        groups = self._aci_client().container_groups
        try:
            return self._arm(f"get group {name}",
                             lambda: groups.get(self.options.resource_group, name))
        except ResourceNotFoundError:
            return None
        except AzureError as exc:
            raise BackendError(explain(exc, f"reading container group {name}")) from None

    def _logs(self, name: str) -> str:
        try:
            logs = self._aci_client().containers.list_logs(
                self.options.resource_group, name, aci.CONTAINER, tail=40)
        except AzureError:
            return "(no logs)"
        return (logs.content or "(empty)")[-1500:]

    # ------------------------------------------------------------------ stop
    def stop(self, handles: Sequence[Handle]) -> None:
        pending = []
        for handle in handles:
            name, kind = handle.instance_id, handle.private.get("kind", KIND_ACI)
            with self._lock:
                self._creates.pop(name, None)
            poller = self._delete(kind, name)
            if poller is not None:
                pending.append((name, poller))
        deadline = time.monotonic() + DELETE_TIMEOUT_S
        for name, poller in pending:
            try:
                poller.result(timeout=max(0.1, deadline - time.monotonic()))
            except ResourceNotFoundError:
                pass
            except AzureError as exc:
                log.warning("%s", explain(exc, f"deleting {name}"))

    def _delete(self, kind: str, name: str) -> LROPoller[Any] | None:
        """Start deleting a group or learner app; None when it is already gone. Never raises."""
        rg = self.options.resource_group
        try:
            if kind == KIND_ACA:
                apps = self._aca_client().container_apps
                poller: LROPoller[Any] = self._arm(
                    f"delete app {name}", lambda: apps.begin_delete(rg, name))
            else:
                groups = self._aci_client().container_groups
                self.delete_pacer.acquire()
                poller = self._arm(f"delete group {name}",
                                   lambda: groups.begin_delete(rg, name))
        except ResourceNotFoundError:
            return None
        except (AzureError, MinionsError) as exc:
            log.warning("%s", explain(exc, f"deleting {name}") if isinstance(exc, AzureError)
                        else f"deleting {name}: {exc}")
            return None
        return poller

    # ------------------------------------------------------------------ find
    def find(self, run_id: str | None = None) -> list[Handle]:
        rg = self.options.resource_group
        found: list[Handle] = []
        try:
            groups = self._arm("list groups", lambda: list(
                self._aci_client().container_groups.list_by_resource_group(rg)))
            found += [h for g in groups
                      if (h := self._found(g.name, g.tags or {}, KIND_ACI, run_id))]
            if self.options.learner_kind == KIND_ACA:
                apps = self._arm("list apps", lambda: list(
                    self._aca_client().container_apps.list_by_resource_group(rg)))
                found += [h for a in apps
                          if (h := self._found(a.name, a.tags or {}, KIND_ACA, run_id))]
        except AzureError as exc:
            raise BackendError(explain(exc, "listing the run's container groups")) from None
        return found

    @staticmethod
    def _found(name: str, tag_map: dict[str, str], kind: str,
               run_id: str | None) -> Handle | None:
        run = tag_map.get(aci.TAG_RUN)
        if run is None or (run_id is not None and run != aci.tag_value(run_id)):
            return None
        run = run_id or run          # a run id past 256 characters is tagged cut and hashed
        return Handle(name, run, tag_map.get(aci.TAG_ROLE, "actor"),
                      aci.resources_from_tags(tag_map),
                      aci.number_tag(tag_map, aci.TAG_REQUESTED) or 0.0,
                      aci.number_tag(tag_map, aci.TAG_EXPIRES), {"kind": kind})

    # ------------------------------------------------------------------ quotas
    def quota(self) -> dict[str, tuple[float, float]]:
        """{'ContainerGroups' | 'StandardCores': (in use, limit)} for the region, from ARM."""
        usages = self._arm("list usage", lambda: list(
            self._aci_client().location.list_usage(self.options.region)))
        out: dict[str, tuple[float, float]] = {}
        for usage in usages:
            key = usage.name.value if usage.name else None
            if key in ("ContainerGroups", "StandardCores"):
                out[key] = (float(usage.current_value or 0), float(usage.limit or 0))
        return out

    def billed_resources(self, resources: Resources) -> Resources:
        """ACI bills the size it runs a group at: CPU and memory to 0.1 (aci.aci_size), so
        1.33 vCPU is billed as 1.4 with sizing = round_up. A GPU learner on Container Apps
        is billed at the listed pair it runs at (aca.aca_size: the GPU profile's size). A
        size that cannot run at all is returned as asked: placing it says why."""
        if resources.gpus:
            if self.options.learner_kind != KIND_ACA:
                return resources
            try:
                return aca.aca_size(resources, self.options, round_up=True)[0]
            except ConfigError:
                return resources
        try:
            return aci.aci_size(resources, self.options, round_up=True)
        except ConfigError:
            return resources

    def max_instances(self, resources: Resources) -> int | None:
        groups_used, groups_limit = 0.0, float(self.options.max_container_groups)
        cores_used, cores_limit = 0.0, float(self.options.max_cores)
        try:
            usage = self.quota()
        except (AzureError, MinionsError) as exc:
            log.warning("could not read the ACI quota (%s); assuming the configured limits",
                        exc)
            usage = {}
        if "ContainerGroups" in usage:
            groups_used, limit = usage["ContainerGroups"]
            groups_limit = min(groups_limit, limit)
        if "StandardCores" in usage:
            cores_used, limit = usage["StandardCores"]
            cores_limit = min(cores_limit, limit)
        by_groups = groups_limit - groups_used
        vcpus = self.billed_resources(resources).vcpus
        by_cores = math.floor((cores_limit - cores_used) / max(vcpus, 1e-9) + 1e-9)
        return max(0, int(min(by_groups, by_cores)))

    # ------------------------------------------------------------------ doctor
    def doctor(self) -> list[Check]:
        from minions_azure.doctor import run_checks

        return run_checks(self)

    def close(self) -> None:
        with self._lock:
            clients, self._aci, self._aca = (self._aci, self._aca), None, None
            observer, self._observer = self._observer, None
        if observer is not None:
            observer.shutdown(wait=True)
        for client in clients:
            if client is not None:
                client.close()
