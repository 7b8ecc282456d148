"""The Azure backend against the ARM emulator: faults, limits, secrets, the GPU learner, doctor."""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from arm_emulator import ArmEmulator, make_backend

from minions.backend import InstanceState, Resources, platform_environment
from minions.backend_tables import open_backend
from minions.errors import ConfigError, LaunchError
from minions.placement import wait_ready
from minions.testing.backend_contract import (
    contract_credentials,
    contract_spec,
    contract_token,
    start,
    tiny_sample,
)
from minions_azure import AzureBackend
from minions_azure.arm import CreatePacer
from minions_azure.config import AzureOptions


def creates(emulator: ArmEmulator) -> list[dict[str, Any]]:
    return [json.loads(r.body) for r in emulator.requests
            if r.method == "PUT" and "/containerGroups/" in r.path]


def wait_until(predicate: Any, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def strip_secure(value: Any) -> Any:
    """A request body without its secure places: ACI secure values and ACA job secrets."""
    if isinstance(value, dict):
        return {k: strip_secure(v) for k, v in value.items() if k not in ("secureValue", "secrets")}
    if isinstance(value, list):
        return [strip_secure(v) for v in value]
    return value


def test_the_group_is_what_aci_needs(azure: AzureBackend, emulator: ArmEmulator) -> None:
    spec = contract_spec(azure)
    [ready] = start(azure, [spec])
    name = ready.instance_id
    [body] = creates(emulator)
    props = body["properties"]
    assert props["restartPolicy"] == "Never" and props["osType"] == "Linux"
    assert props["ipAddress"]["type"] == "Public"
    assert props["ipAddress"]["ports"] == [{"protocol": "TCP", "port": 50051}]
    container = props["containers"][0]["properties"]
    assert container["resources"]["requests"] == {"cpu": 1.0, "memoryInGB": 1.0}
    assert container["image"] == "minions.azurecr.io/minions:test"
    secure = {v["name"]: v["secureValue"] for v in container["environmentVariables"]
              if "secureValue" in v}
    plain = {v["name"]: v["value"] for v in container["environmentVariables"] if "value" in v}
    assert secure == spec.secrets and set(secure) == {
        "MINIONS_TOKEN", "MINIONS_TLS_CERT", "MINIONS_TLS_KEY"}
    # the core's environment, unchanged, plus only where the platform has it listen
    assert plain == {**spec.environment, **platform_environment("0.0.0.0", 50051, name)}
    assert plain["MINIONS_ROLE"] == "actor" and plain["MINIONS_HOST"] == "0.0.0.0"
    assert body["tags"]["minions-run"] == "contract" and body["tags"]["minions-role"] == "actor"
    assert float(body["tags"]["minions-expires-at"]) == pytest.approx(spec.expires_at, abs=1)
    assert body["location"] == "eastus"


def test_registry_identity_and_subnet(emulator: ArmEmulator, tmp_path: Path) -> None:
    identity = ("/subscriptions/s/resourceGroups/minions-rg/providers/"
                "Microsoft.ManagedIdentity/userAssignedIdentities/minions-pull")
    subnet = "/subscriptions/s/resourceGroups/minions-rg/providers/Microsoft.Network/vnet/s/x"
    backend = make_backend(emulator, tmp_path, registry_identity=identity,
                           registry_server="minions.azurecr.io", subnet_id=subnet)
    handles = backend.place([contract_spec(backend)])
    backend.stop(handles)
    [body] = creates(emulator)
    assert body["identity"] == {"type": "UserAssigned", "userAssignedIdentities": {identity: {}}}
    assert body["properties"]["imageRegistryCredentials"] == [
        {"server": "minions.azurecr.io", "identity": identity}]
    assert body["properties"]["subnetIds"] == [{"id": subnet}]
    assert body["properties"]["ipAddress"]["type"] == "Private"


def test_registry_password_goes_only_into_the_registry_credentials(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    backend = make_backend(emulator, tmp_path, registry_server="reg.example.io",
                           registry_username="puller", registry_password="pw-0123456789")
    assert "pw-0123456789" not in repr(backend.options)
    [handle] = backend.place([contract_spec(backend)])
    view = backend._get_group(handle.instance_id)
    backend.stop([handle])
    [body] = creates(emulator)
    assert body["properties"]["imageRegistryCredentials"] == [
        {"server": "reg.example.io", "username": "puller", "password": "pw-0123456789"}]
    assert "pw-0123456789" not in json.dumps(view.as_dict())    # ARM never returns it


def test_throttling_is_retried_after_retry_after_and_counted(
        azure: AzureBackend, emulator: ArmEmulator, caplog: pytest.LogCaptureFixture) -> None:
    emulator.throttle("create_group", 2, retry_after=0.3)
    began = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="minions.azure"):
        [ready] = start(azure, [contract_spec(azure)])
        assert time.monotonic() - began >= 0.6        # it waited what Retry-After asked, twice
        assert azure.retries == 2
        emulator.fail("get_group", 1, status=503, code="ServerBusy")
        [seen] = azure.observe([ready.handle])
        assert seen.state == InstanceState.RUNNING and seen.address == ready.address
    assert azure.retries == 3
    assert len(creates(emulator)) == 3
    assert sum("TooManyRequests" in r.message for r in caplog.records) == 2
    assert any("(3 ARM retries so far)" in r.message for r in caplog.records)


def test_a_reset_connection_is_retried(azure: AzureBackend, emulator: ArmEmulator) -> None:
    emulator.reset("create_group", 1)
    emulator.reset("delete_group", 1)
    handles = azure.place([contract_spec(azure)])
    assert azure.retries == 1
    azure.stop(handles)
    assert azure.retries == 2
    assert emulator.groups == {}


def test_resets_past_the_retries_are_a_launch_error(emulator: ArmEmulator,
                                                   tmp_path: Path) -> None:
    backend = make_backend(emulator, tmp_path, retry_attempts=2)
    emulator.reset("create_group", 2)
    with pytest.raises(LaunchError, match="could not reach Azure"):
        backend.place([contract_spec(backend)])
    assert backend.retries == 1 and emulator.groups == {}


def test_quota_error_is_not_retried_and_a_partial_launch_leaves_nothing(
        azure: AzureBackend, emulator: ArmEmulator) -> None:
    emulator.group_limit = 2
    specs = [contract_spec(azure) for _ in range(3)]
    with pytest.raises(LaunchError) as caught:
        azure.place(specs)
    message = str(caught.value)
    assert "container group quota is used up" in message and "ContainerGroupQuotaReached" in message
    assert "Fix: delete leftovers (minions gc --backend azure --all)" in message
    assert len(creates(emulator)) == 3                  # the third was refused once, not retried
    assert azure.retries == 0
    assert emulator.groups == {}
    assert wait_until(lambda: emulator.live_processes() == [])
    assert azure.find(None) == []


def test_core_quota_and_max_instances(azure: AzureBackend, emulator: ArmEmulator) -> None:
    emulator.core_limit = 9
    assert azure.max_instances(Resources(2.0, 4.0)) == 4
    handles = azure.place([replace(contract_spec(azure), resources=Resources(3.0, 1.0))])
    assert azure.max_instances(Resources(2.0, 4.0)) == 3
    assert azure.max_instances(Resources(1.0, 1.0)) == 6
    emulator.group_limit = 3
    assert azure.max_instances(Resources(0.5, 1.0)) == 2
    with pytest.raises(LaunchError, match="vCPU quota is used up"):   # 3 + 4 + 4 > 9
        azure.place([replace(contract_spec(azure), resources=Resources(4.0, 1.0))] * 2)
    azure.stop(handles)


def test_a_group_that_never_starts_is_reported_and_removed(
        azure: AzureBackend, emulator: ArmEmulator) -> None:
    emulator.never_start = 1
    handles = azure.place([contract_spec(azure)])
    began = time.monotonic()
    [result] = wait_ready(azure, handles, 1.5, contract_credentials(azure))
    assert isinstance(result, LaunchError)
    assert "was not running with an address after 1.5 s" in str(result)
    assert time.monotonic() - began < 5.0
    [seen] = azure.observe(handles)     # the platform's view says what it waits for
    assert seen.state == InstanceState.PENDING and "Waiting (Pulling image)" in seen.reason
    azure.stop(handles)
    assert emulator.groups == {}
    [seen] = azure.observe(handles)
    assert seen.state == InstanceState.STOPPED and "is gone" in seen.reason


def test_a_failed_provisioning_says_why_and_what_to_do(
        azure: AzureBackend, emulator: ArmEmulator) -> None:
    emulator.provisioning_errors.append(
        ("InaccessibleImage", "The image 'minions.azurecr.io/minions:test' is not accessible."))
    handles = azure.place([contract_spec(azure)])
    [result] = wait_ready(azure, handles, 30.0, contract_credentials(azure))
    assert isinstance(result, LaunchError)
    assert "ACI could not pull the image (InaccessibleImage: The image" in str(result)
    assert "Fix: check backend.azure.image" in str(result)
    [seen] = azure.observe(handles)
    assert seen.state == InstanceState.FAILED and "InaccessibleImage" in seen.reason
    azure.stop(handles)
    assert emulator.groups == {}


def test_a_crashed_function_reports_its_log(azure: AzureBackend) -> None:
    handles = azure.place([contract_spec(azure, MINIONS_MAX_LIFETIME_S="never")])
    [result] = wait_ready(azure, handles, 60.0, contract_credentials(azure))
    assert isinstance(result, LaunchError)
    assert re.search(r"(?s)exited with code 2.*its log ends:.*MINIONS_MAX_LIFETIME_S",
                     str(result)), result
    [seen] = azure.observe(handles)
    assert seen.state == InstanceState.STOPPED and not seen.interrupted
    azure.stop(handles)


def test_the_token_travels_only_as_a_secure_value(
        azure: AzureBackend, emulator: ArmEmulator, caplog: pytest.LogCaptureFixture) -> None:
    token = contract_token()
    with caplog.at_level(logging.DEBUG):
        [ready] = start(azure, [contract_spec(azure)])
        assert tiny_sample(ready, contract_credentials(azure)) == 16
        listed = azure.find("contract")
        azure.stop([ready.handle])
    assert listed and all(token not in repr(h) for h in listed)
    bodies = emulator.bodies()
    assert any(token in b for b in bodies)               # it did travel: as a secure value
    assert all(token not in json.dumps(strip_secure(json.loads(b))) for b in bodies)
    assert all(token not in r.getMessage() for r in caplog.records)
    assert token not in repr(ready)


def test_options_are_checked_on_load(emulator: ArmEmulator) -> None:
    with pytest.raises(ConfigError, match=r"static_token.*loopback"):
        AzureOptions.from_mapping({"static_token": "x", "endpoint": "https://management.azure.com"})
    with pytest.raises(ConfigError, match="not a known option"):
        AzureOptions.from_mapping({"resourcegroup": "x"})
    with pytest.raises(ConfigError, match="learner_kind"):
        AzureOptions.from_mapping({"learner_kind": "gpu"})
    # a missing learner option loads (doctor lists it with the others), and placing refuses
    assert any(e.field.endswith("containerapps_environment_id") for e in
               AzureOptions.from_mapping({"learner_kind": "containerapps"}).missing())
    with pytest.raises(ConfigError, match=r"vcpu_second.*no longer an option") as moved:
        AzureOptions.from_mapping({"vcpu_second": 1e-5})
    assert "[backend.azure.prices]" in moved.value.fix and "vcpu_hour" in moved.value.fix
    with pytest.raises(ConfigError, match=r"subscription_id.*is not set"):
        AzureOptions.from_mapping({}, env={}).require_target()
    env = {k: str(v) for k, v in emulator.environment().items()}
    from_env = AzureOptions.from_mapping({"region": "westeurope"}, env=env)
    assert from_env.resource_group == "minions-rg" and from_env.region == "westeurope"
    assert from_env.poll_interval_s == 0.1 and from_env.doctor_probe is True


def test_creates_are_paced_under_the_hourly_limit() -> None:
    pacer = CreatePacer(per_window=2, window_s=0.4, spacing_s=0.05, max_wait_s=1.0)
    start = time.monotonic()
    for _ in range(3):
        pacer.acquire()
    assert time.monotonic() - start >= 0.39             # the third waited for the window
    strict = CreatePacer(per_window=1, window_s=3600.0, spacing_s=0.0, max_wait_s=1.0)
    strict.acquire()
    with pytest.raises(LaunchError, match="1 container group creates in the last 3600 s"):
        strict.acquire()


def test_doctor_passes_against_the_emulator_and_names_fixes(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    checks = make_backend(emulator, tmp_path).doctor()
    assert [c.name for c in checks] == ["price sheet", "options", "credentials",
                                        "resource group", "quota", "image"]
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]
    assert emulator.groups == {}                     # the image probe was deleted
    missing = make_backend(emulator, tmp_path, resource_group="nope").doctor()
    assert not missing[-1].ok and missing[-1].name == "resource group"
    assert "does not exist" in missing[-1].detail and "az group create" in missing[-1].fix
    emulator.group_limit = 1
    quota = {c.name: c for c in make_backend(emulator, tmp_path, doctor_probe=False).doctor()}
    assert not quota["quota"].ok and "minions gc" in quota["quota"].fix


def test_price_sheets_are_dated_and_the_core_overrides_them(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    from minions_azure.prices import ACA_GPU_SECOND, ACI_LINUX_EAST_US, aca_gpu_sheet, price_sheet

    assert price_sheet() is ACI_LINUX_EAST_US
    one_hour = ACI_LINUX_EAST_US.cost(Resources(1.0, 1.5), 3600)
    assert one_hour == pytest.approx(0.0405 + 1.5 * 0.00445)
    gpu = aca_gpu_sheet(AzureOptions(learner_kind="containerapps", gpu_type="T4",
                                     containerapps_environment_id="/e"))
    assert gpu.gpu_second == ACA_GPU_SECOND["T4"] and "T4" in gpu.name and gpu.as_of
    # 4 vCPU, 16 GiB and a T4 for an hour at Container Apps rates
    assert gpu.cost(Resources(4.0, 16 * 2**30 / 1e9, 1), 3600) == pytest.approx(
        (4 * 0.000024 + 16 * 0.000003 + 0.000290) * 3600)
    # [backend.azure.prices] is the core's: it overrides the sheet of each role
    section = {**emulator.options(learner_kind="containerapps",
                                  containerapps_environment_id="/e"),
               "prices": {"vcpu_hour": 0.036, "learner": {"gpu_hour": 3.6}}}
    opened = open_backend("azure", section, tmp_path / "runs")
    assert isinstance(opened.backend, AzureBackend)
    actor, learner = opened.price_sheet("actor"), opened.price_sheet("learner")
    assert actor.vcpu_second == pytest.approx(1e-5)
    assert actor.gb_second == ACI_LINUX_EAST_US.gb_second and actor.as_of == "config"
    assert learner.gpu_second == pytest.approx(1e-3) and learner.vcpu_second == pytest.approx(1e-5)
    assert "Container Apps" in learner.name
    opened.backend.close()
