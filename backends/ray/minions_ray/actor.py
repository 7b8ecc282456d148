"""The Ray actor that serves one minions runtime, in the actor's own process.

The runtime runs in the actor process itself (no subprocess): `Runtime` is
built and started in `__init__`, so a runtime that cannot start (bad settings,
a port it cannot bind) fails the actor's creation and the error reaches the
driver through `address()`. There are no signal handlers (`serve()` sets them,
and an actor method is not the main thread); the actor is stopped with
`ray.kill`. When the runtime stops by itself (idle, lifetime, Shutdown) the
process exits, so nothing lingers holding the node's CPUs.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Mapping

from minions.backend import platform_environment

EXIT_GRACE_S = 0.5
"""Between the runtime's stop and the process's exit: `wait_stopped` answers first."""


class RuntimeActor:
    def __init__(self, environment: Mapping[str, str], secrets: Mapping[str, str],
                 instance_id: str) -> None:
        import ray

        from minions.runtime.server import Runtime
        from minions.runtime.settings import RuntimeSettings

        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
        self.node_ip = ray.util.get_node_ip_address()
        settings = RuntimeSettings.from_env(
            {**environment, **secrets, **platform_environment(self.node_ip, 0, instance_id)})
        self.runtime = Runtime(settings)
        self.runtime.start()
        threading.Thread(target=self._exit_when_stopped, name="exit", daemon=True).start()

    def address(self) -> str:
        """host:port the runtime serves on: the node's IP and the port it bound."""
        return f"{self.node_ip}:{self.runtime.port}"

    def versions(self) -> dict[str, str]:
        return _versions()

    def wait_stopped(self) -> str:
        """Returns when the runtime has stopped, with the reason it gave."""
        return self.runtime.wait()

    def _exit_when_stopped(self) -> None:
        reason = self.runtime.wait()
        logging.getLogger("minions.runtime").info("exited: %s", reason)
        time.sleep(EXIT_GRACE_S)
        sys.stderr.flush()
        os._exit(0)


def _versions() -> dict[str, str]:
    from importlib.metadata import version

    return {"python": ".".join(map(str, sys.version_info[:3])), "minions": version("minions"),
            "ray": version("ray")}


def versions() -> dict[str, str]:
    """Python, minions and Ray versions of this process (a worker's, in a Ray task)."""
    return _versions()
