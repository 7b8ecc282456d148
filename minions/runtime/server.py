"""The gRPC server of the function runtime: the servicer, limits, health, self-shutdown.

The token check and the per-call bounds are in `minions.runtime.guard`.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from typing import NoReturn

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from minions import serde, wire
from minions.errors import ConfigError, WireError, WorkloadError
from minions.protocol import LearnResult, LearnTask
from minions.runtime.cpus import CpuShare, FittedThreads, ThreadChoice
from minions.runtime.faults import FaultPlan
from minions.runtime.functions import (
    ActorFunction,
    CacheMiss,
    LearnerFunction,
    set_threads,
    warm_up,
)
from minions.runtime.guard import DEADLINE_MARGIN_S, Activity, CallWatch, TokenInterceptor
from minions.runtime.settings import RuntimeSettings
from minions.v1 import function_pb2 as pb
from minions.v1 import function_pb2_grpc as pb_grpc
from minions.wire import SERVICE_NAME

log = logging.getLogger("minions.runtime")

INTERNAL_MESSAGE = "internal error in the function; its log has the details"


def _abort_for(context: grpc.ServicerContext, exc: BaseException) -> NoReturn:
    """Answer a failed call: our own errors say what was wrong (their messages are
    written by us and echo no request data); anything else is a fixed message,
    with the traceback in the function's log only."""
    if isinstance(exc, CacheMiss):
        context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(exc))
    if isinstance(exc, WireError | ConfigError | WorkloadError):
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
    if isinstance(exc, ValueError | TypeError | KeyError | IndexError | RecursionError):
        log.warning("refused a malformed request", exc_info=exc)
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, "malformed request")
    log.exception("call failed")
    context.abort(grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE)
    raise AssertionError("context.abort returned")  # it always raises


class FunctionServicer(pb_grpc.FunctionServicer):
    def __init__(self, settings: RuntimeSettings, on_shutdown: Callable[[str], None],
                 faults: FaultPlan | None = None,
                 on_configure: Callable[[RuntimeSettings], None] | None = None) -> None:
        self._on_shutdown = on_shutdown
        self._on_configure = on_configure
        self._lock = threading.Lock()  # one computation at a time: a function owns its CPUs
        self._receiving = threading.Lock()
        """Held while a Learn stream is received: one at a time, so no caller can make
        a learner buffer several batches at once."""
        self._take(settings, faults or FaultPlan())

    def _take(self, settings: RuntimeSettings, faults: FaultPlan) -> None:
        """Serve with `settings`: at start, or once a generic runtime is configured."""
        self.settings = settings
        self.faults = faults
        self._actor = ActorFunction(settings.env_modules, settings.env_path,
                                    settings.max_envs, settings.max_call_steps)
        self._learner = LearnerFunction(settings.env_modules, settings.env_path, self.faults)
        self._cpus = CpuShare()
        self._thread_choice = ThreadChoice()

    def _serves(self, role: str, context: grpc.ServicerContext) -> None:
        if self.settings.boot_token:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                          "this runtime has no run yet: Configure it first")
        if self.settings.role not in (role, "any"):
            context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                          f"this instance is a {self.settings.role}, not a {role}")

    def Sample(self, request: pb.SampleRequest, context: grpc.ServicerContext
               ) -> Iterator[pb.SampleChunk]:
        self._serves("actor", context)
        fault = self.faults.draw_call("actor")
        try:
            task = serde.sample_request_from_proto(request, self.settings.max_message_bytes)
            self._actor.check_size(task.num_envs, task.steps_per_env)  # before the lock
            with self._lock:
                result = self._actor.sample(task)
        except Exception as exc:
            _abort_for(context, exc)
        self.faults.slow_down("actor", result.stats.sample_seconds)
        chunks = list(serde.sample_result_to_stream(result))
        if fault == "hang":
            time.sleep(1e9)
        if fault == "crash":  # die with half the stream sent
            yield from chunks[: len(chunks) // 2]
            os._exit(137)
        yield from chunks

    def Learn(self, request_iterator: Iterator[pb.LearnChunk], context: grpc.ServicerContext
              ) -> pb.LearnReply:
        self._serves("learner", context)
        if not self._receiving.acquire(blocking=False):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          "this learner is already receiving a Learn stream")
        try:
            start = time.perf_counter()
            try:
                task = serde.learn_task_from_stream(request_iterator,
                                                    self.settings.max_batch_bytes)
            finally:
                self._receiving.release()
            received = time.perf_counter() - start
            fault = self.faults.draw_call("learner")
            if fault == "hang":
                time.sleep(1e9)
            if fault == "crash":
                os._exit(137)
            with self._lock:
                result = self._learn_on_free_cpus(task, received)
            self.faults.slow_down("learner", result.stats.learn_seconds)
            reply = serde.learn_reply_to_proto(result)
        except Exception as exc:
            _abort_for(context, exc)
        if reply.ByteSize() > self.settings.max_reply_bytes:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED,
                          f"reply of {reply.ByteSize()} bytes is over MINIONS_MAX_REPLY_BYTES")
        return reply

    def _learn_on_free_cpus(self, task: LearnTask, received: float) -> LearnResult:
        """The update on as many torch threads as the function's vCPUs, cut to the CPUs
        other processes left free during the last epoch, or fewer where fewer were timed
        faster (minions.runtime.cpus)."""
        with FittedThreads(self._cpus, self.settings.threads, set_threads,
                           torch.get_num_threads, task.workload.epochs,
                           self._thread_choice) as fitted:
            return self._learner.learn(task, received, between_epochs=fitted.refit)

    def Shutdown(self, request: pb.ShutdownRequest, context: grpc.ServicerContext
                 ) -> pb.ShutdownReply:
        self._on_shutdown(f"Shutdown call: {request.reason or 'no reason given'}")
        return pb.ShutdownReply()

    def Configure(self, request: pb.ConfigureRequest, context: grpc.ServicerContext
                  ) -> pb.ConfigureReply:
        """Take the run's settings, once (the guard let it in with the boot token)."""
        with self._lock:
            if not self.settings.boot_token:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                              "this runtime is configured already")
            try:
                variables = json.loads(request.settings_json)
                if not (isinstance(variables, dict) and all(
                        isinstance(k, str) and isinstance(v, str) for k, v in variables.items())):
                    raise WireError("settings_json must be one JSON object of strings")
                run = self.settings.configured(variables)
            except (ValueError, RecursionError):
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, "settings_json is not JSON")
            except (WireError, ConfigError) as exc:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
            self._take(run, FaultPlan.from_env(run.faults, run.instance_id))
            if self._on_configure is not None:
                self._on_configure(run)
        log.info("configured for run %s as %s", run.run_id, run.role)
        return pb.ConfigureReply(role=run.role)


MAX_CONNECTION_IDLE_S = 120.0
"""A connection with no call for this long is closed (the driver's channel reconnects)."""
MAX_CONNECTION_AGE_S = 1800.0
"""Every connection is closed after this long, once its calls are done (the grace)."""
KEEPALIVE_S, KEEPALIVE_TIMEOUT_S = 60.0, 20.0
"""The server pings a quiet connection this often, and drops it if no answer comes."""


def server_options(settings: RuntimeSettings) -> list[tuple[str, int]]:
    """gRPC server options: message limits (`minions.wire`, as the settings set them), and
    bounds on what a connection may hold."""
    ms = 1000
    return [
        *wire.message_options(settings.max_message_bytes, settings.max_reply_bytes),
        ("grpc.so_reuseport", 0),
        ("grpc.max_concurrent_streams", settings.workers * 4),
        ("grpc.max_connection_idle_ms", int(MAX_CONNECTION_IDLE_S * ms)),
        ("grpc.max_connection_age_ms", int(MAX_CONNECTION_AGE_S * ms)),
        ("grpc.max_connection_age_grace_ms", int((settings.call_timeout_s + 10.0) * ms)),
        ("grpc.keepalive_time_ms", int(KEEPALIVE_S * ms)),
        ("grpc.keepalive_timeout_ms", int(KEEPALIVE_TIMEOUT_S * ms)),
    ]


class Runtime:
    """A running server plus its watchdog; `wait()` returns the reason it stopped."""

    def __init__(self, settings: RuntimeSettings) -> None:
        self.settings = settings
        self.activity = Activity()
        self._stopped = threading.Event()
        self.reason = ""
        faults = FaultPlan.from_env(settings.faults, settings.instance_id)
        faults.at_start()
        set_threads(settings.threads)
        warm_up(settings.role)
        self.watch = CallWatch(settings.call_timeout_s, settings.stream_idle_s,
                               max_calls=settings.workers * 4)
        self.guard = TokenInterceptor(settings.token or settings.boot_token, self.activity,
                                      self.watch)
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=settings.workers),
            interceptors=[self.guard],
            options=server_options(settings),
        )
        pb_grpc.add_FunctionServicer_to_server(
            FunctionServicer(settings, self.stop, faults, self._configured), self.server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        bind = f"{settings.host}:{settings.port}"
        if settings.tls_cert:
            credentials = grpc.ssl_server_credentials(
                [(settings.tls_key.encode(), settings.tls_cert.encode())])
            self.port = self.server.add_secure_port(bind, credentials)
        else:
            self.port = self.server.add_insecure_port(bind)
        if self.port == 0:
            raise OSError(f"could not bind {settings.host}:{settings.port}")
        self.started = time.monotonic()

    def start(self) -> None:
        self.server.start()
        for service in ("", SERVICE_NAME):
            self.health.set(service, health_pb2.HealthCheckResponse.SERVING)
        if self.settings.port_file:
            tmp = f"{self.settings.port_file}.tmp"
            with open(tmp, "w") as fh:
                fh.write(str(self.port))
            os.replace(tmp, self.settings.port_file)
        if self.settings.port_fd >= 0:  # the local backend's pipe: no file anyone could plant
            with os.fdopen(self.settings.port_fd, "w") as pipe:
                pipe.write(f"{self.port}\n")
        log.info("serving %s on %s:%d", self.settings.role, self.settings.host, self.port)
        threading.Thread(target=self._watchdog, name="watchdog", daemon=True).start()

    def _configured(self, run: RuntimeSettings) -> None:
        """A generic runtime took its run: only the run's token from now on, its limits."""
        self.guard.accept_only(run.token)
        self.watch.call_timeout_s = run.call_timeout_s + DEADLINE_MARGIN_S
        self.watch.stream_idle_s = run.stream_idle_s
        set_threads(run.threads)
        self.settings = run

    def _watchdog(self) -> None:
        while not self._stopped.wait(0.5):
            s = self.settings  # a Configure call may bring other limits
            if time.monotonic() - self.started > s.max_lifetime_s:
                self.stop(f"maximum lifetime of {s.max_lifetime_s:g} s reached")
            elif self.activity.idle_for() > s.idle_limit_s:
                self.stop(f"idle for more than {s.idle_limit_s:g} s")

    def stop(self, reason: str) -> None:
        if self._stopped.is_set():
            return
        self.reason = reason
        self._stopped.set()
        log.info("stopping: %s", reason)
        self.health.enter_graceful_shutdown()
        self.watch.stop()
        threading.Thread(target=self.server.stop, args=(2.0,), daemon=True).start()

    def wait(self) -> str:
        self._stopped.wait()
        self.server.wait_for_termination(timeout=5.0)
        return self.reason


def serve(settings: RuntimeSettings) -> str:
    runtime = Runtime(settings)
    signal.signal(signal.SIGTERM, lambda *_: runtime.stop("SIGTERM"))
    signal.signal(signal.SIGINT, lambda *_: runtime.stop("SIGINT"))
    runtime.start()
    return runtime.wait()
