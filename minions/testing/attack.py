"""A client with no token that holds bodiless calls open on every function of a run.

What the outside security review did to stall runs: open a call, send its
headers and never a request body. The flood keeps `calls_per_instance` such
calls open on every instance it is shown, opening a new one `reopen_s` after
one ends, until it is stopped or its `limit_s` passes. It is for tests and
benches on this machine: it only targets the addresses `targets()` returns
(loopback instances of our own runs), and stops by itself.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import grpc

METHODS = ("/minions.v1.Function/Sample", "/minions.v1.Function/Learn",
           "/grpc.health.v1.Health/Check")


def local_run_targets(run_dir: Path) -> Callable[[], list[str]]:
    """The addresses of a local-backend run's live instances, from their records."""
    def targets() -> list[str]:
        found = []
        for record in (run_dir / "instances").glob("*.json"):
            try:
                port = json.loads(record.read_text()).get("port")
            except (OSError, ValueError):
                continue
            if port:
                found.append(f"127.0.0.1:{int(port)}")
        return found
    return targets


@dataclass
class BodilessFlood:
    targets: Callable[[], list[str]]
    calls_per_instance: int = 16
    limit_s: float = 300.0
    reopen_s: float = 0.25
    """A held call that ends (the runtime refuses it) is opened again this much later:
    the flood holds its calls open, it does not hammer. (Opening calls as fast as it
    can from the run's own two cores would measure the attacker's CPU, not the run's
    resistance; a rate of refused calls is a network control's to limit.)"""
    opened: int = 0
    """Calls opened in all (each a new HTTP/2 stream with headers and no body)."""
    ended: dict[str, int] = field(default_factory=dict)
    """How the opened calls ended, by status code name."""
    _stop: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _open: set[threading.Event] = field(default_factory=set)
    """One event per call held open: set when the call ends, which ends its request
    stream (and the gRPC thread that reads it; a stream that outlived its call would
    hold that thread until the flood stops, thousands of them)."""
    _threads: list[threading.Thread] = field(default_factory=list)

    def __enter__(self) -> BodilessFlood:
        watcher = threading.Thread(target=self._watch, name="flood", daemon=True)
        watcher.start()
        self._threads.append(watcher)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        with self._lock:
            for ended in self._open:
                ended.set()
        deadline = time.monotonic() + 10.0
        for thread in self._threads:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))

    def _watch(self) -> None:
        """Start a holder per new instance as the run launches them."""
        seen: set[str] = set()
        deadline = time.monotonic() + self.limit_s
        while not self._stop.wait(0.05) and time.monotonic() < deadline:
            for address in self.targets():
                if address in seen:
                    continue
                seen.add(address)
                for slot in range(self.calls_per_instance):
                    holder = threading.Thread(target=self._hold, daemon=True,
                                              args=(address, METHODS[slot % len(METHODS)],
                                                    deadline))
                    holder.start()
                    self._threads.append(holder)

    @staticmethod
    def _nothing_until(ended: threading.Event) -> Iterator[bytes]:
        """A request stream that sends nothing, not even its end, until `ended` is set."""
        ended.wait()
        return
        yield b""  # a generator that yields nothing

    def _hold(self, address: str, method: str, deadline: float) -> None:
        """Keep one bodiless call open on `address`: a new one each time one ends."""
        with grpc.insecure_channel(address) as channel:
            call = channel.stream_stream(method, request_serializer=bytes,
                                         response_deserializer=bytes)
            while not self._stop.is_set() and time.monotonic() < deadline:
                ended = threading.Event()
                with self._lock:
                    self.opened += 1
                    self._open.add(ended)
                try:
                    responses = call(self._nothing_until(ended),
                                     timeout=max(0.1, deadline - time.monotonic()))
                    for _ in responses:
                        pass
                    code = "OK"
                except grpc.RpcError as exc:
                    code = exc.code().name
                finally:
                    ended.set()
                    with self._lock:
                        self._open.discard(ended)
                with self._lock:
                    self.ended[code] = self.ended.get(code, 0) + 1
                if code == "UNAVAILABLE":  # the instance is gone: stop holding it
                    return
                self._stop.wait(self.reopen_s)
