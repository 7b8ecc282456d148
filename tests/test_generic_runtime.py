"""A runtime started before its run exists takes the run's configuration, once, securely.

A pool can start generic instances (a boot token, no run) ahead of time; the
driver then hands each its run with Configure, called with the boot token.
From then on only the run's token is accepted, the boot token never again,
and a second Configure is refused.
"""

from __future__ import annotations

import pytest

from minions.backend import LaunchSpec, Resources
from minions.client import configure
from minions.errors import FunctionError
from minions.placement import Credentials, wait_ready
from minions.runtime.settings import RuntimeSettings
from minions.testing.backend_contract import tiny_sample
from minions_local import LocalBackend

BOOT = "boot-token-0123456789abcdef-0001"
RUN = "run-token-0123456789abcdef-000002"


def generic_spec(backend: LocalBackend) -> LaunchSpec:
    settings = RuntimeSettings(token="", boot_token=BOOT, idle_limit_s=60.0)
    return LaunchSpec(run_id="pool", role="any", resources=Resources(1.0, 1.0),
                      environment=settings.to_env(), secrets=settings.secrets(),
                      expires_at=0.0)


def run_variables(role: str = "actor") -> dict[str, str]:
    run = RuntimeSettings(token=RUN, run_id="the-run", role=role, idle_limit_s=60.0)
    return {**run.to_env(), **run.secrets()}


def test_a_generic_runtime_serves_its_run_once_configured(local_backend: LocalBackend) -> None:
    handles = local_backend.place([generic_spec(local_backend)])
    try:
        [ready] = wait_ready(local_backend, handles, 60.0, Credentials(BOOT))
        assert not isinstance(ready, Exception), ready
        with pytest.raises(FunctionError, match=r"FAILED_PRECONDITION: .*Configure it first"):
            tiny_sample(ready, Credentials(BOOT))      # no run yet: nothing to sample for
        with pytest.raises(FunctionError, match="UNAUTHENTICATED"):
            configure(ready.address, "not-the-boot-token-0123456789", run_variables())
        assert configure(ready.address, BOOT, run_variables()) == "actor"
        assert tiny_sample(ready, Credentials(RUN)) == 16
        with pytest.raises(FunctionError, match="UNAUTHENTICATED"):
            tiny_sample(ready, Credentials(BOOT))      # the boot token is spent
        with pytest.raises(FunctionError, match=r"FAILED_PRECONDITION: .*configured already"):
            configure(ready.address, RUN, run_variables("learner"))
    finally:
        local_backend.stop(handles)


def test_configure_refuses_what_only_the_start_decides(local_backend: LocalBackend) -> None:
    handles = local_backend.place([generic_spec(local_backend)])
    try:
        [ready] = wait_ready(local_backend, handles, 60.0, Credentials(BOOT))
        assert not isinstance(ready, Exception), ready
        for bad in ({**run_variables(), "MINIONS_HOST": "0.0.0.0"},
                    {**run_variables(), "MINIONS_PORT_FD": "3"},
                    {"MINIONS_ROLE": "actor"}):        # no run token
            with pytest.raises(FunctionError, match="INVALID_ARGUMENT"):
                configure(ready.address, BOOT, bad)
        assert configure(ready.address, BOOT, run_variables()) == "actor"  # still unconfigured
    finally:
        local_backend.stop(handles)


def test_boot_and_run_tokens_are_exclusive() -> None:
    from minions.errors import ConfigError

    with pytest.raises(ConfigError, match="both set"):
        RuntimeSettings.from_env({"MINIONS_TOKEN": RUN, "MINIONS_BOOT_TOKEN": BOOT})
    assert RuntimeSettings.from_env({"MINIONS_BOOT_TOKEN": BOOT}).role == "any"
