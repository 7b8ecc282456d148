"""The GPU learner as a Container App with TCP ingress, and ARM's async operations, against
the ARM emulator (real SDK clients, real runtimes, TLS on)."""

from __future__ import annotations

import json
import socket
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from arm_emulator import ArmEmulator, ArmError, make_backend

from minions.backend import InstanceState, Resources
from minions.errors import ConfigError, LaunchError
from minions.placement import wait_ready
from minions.testing.backend_contract import (
    contract_credentials,
    contract_spec,
    contract_token,
    start,
)
from minions_azure import AzureBackend, aca
from minions_azure.config import AzureOptions

ENV_ID = ("/subscriptions/s/resourceGroups/minions-rg/providers/Microsoft.App/"
          "managedEnvironments/minions-env")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def learner_backend(emulator: ArmEmulator, tmp_path: Path, **extra: Any) -> AzureBackend:
    extra.setdefault("sizing", "round_up")      # the A100 profile has one size: 24 / 220Gi
    return make_backend(emulator, tmp_path, learner_kind="containerapps", gpu_type="A100",
                        containerapps_environment_id=ENV_ID,
                        learner_exposed_port=extra.pop("port", None) or free_port(), **extra)


def learner_spec(backend: AzureBackend, **env: str) -> Any:
    # one vCPU: MINIONS_THREADS follows the vCPUs, and this machine has two cores
    return replace(contract_spec(backend, "learner", **env),
                   resources=Resources(1.0, 2.5, 1, "A100"))


def app_puts(emulator: ArmEmulator) -> list[dict[str, Any]]:
    return [json.loads(r.body) for r in emulator.requests
            if r.method == "PUT" and "/containerApps/" in r.path]


def test_the_gpu_learner_is_a_container_app_reached_at_its_ingress_fqdn(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    backend = learner_backend(emulator, tmp_path)
    spec = learner_spec(backend)
    [ready] = start(backend, [spec])
    name = ready.instance_id
    port = backend.options.learner_exposed_port
    # the address is what ARM returned (ingress.fqdn : exposedPort), not an IP nor an option
    assert ready.address == f"{name}.minions-env.localhost:{port}"
    [put] = app_puts(emulator)
    props = put["properties"]
    assert props["workloadProfileName"] == "gpu" and props["environmentId"] == ENV_ID
    assert props["configuration"]["ingress"] == {
        "external": True, "transport": "tcp", "targetPort": 50051, "exposedPort": port}
    assert props["template"]["scale"] == {"minReplicas": 1, "maxReplicas": 1}
    container = props["template"]["containers"][0]
    # the A100 profile's one pair, memory in GiB; the handle (the ledger) bills it in GB
    assert container["resources"] == {"cpu": 24.0, "memory": "220Gi"}
    sized = Resources(24.0, 236.223, 1, "A100")
    assert ready.handle.resources == sized == backend.billed_resources(spec.resources)
    assert {"name": "MINIONS_TOKEN", "secretRef": "minions-token"} in container["env"]
    assert {"name": "minions-token", "value": contract_token()} in props["configuration"][
        "secrets"]
    assert put["tags"]["minions-run"] == "contract" and put["tags"]["minions-role"] == "learner"
    assert float(put["tags"]["minions-expires-at"]) == pytest.approx(spec.expires_at, abs=1)
    # ARM never returns the secret, and neither does anything the backend reads
    assert contract_token() not in json.dumps(backend._get_app(name).as_dict())
    [found] = backend.find("contract")
    assert (found.instance_id, found.role, found.resources) == (name, "learner", sized)
    other = learner_backend(emulator, tmp_path, port=port)   # gc, a resumed run
    [seen] = other.observe(other.find("contract"))
    assert seen.state == InstanceState.RUNNING and seen.address == ready.address
    other.close()
    sheet = backend.price_sheet_for("learner")
    assert sheet.gpu_second > 0 and "Container Apps" in sheet.name
    backend.stop([ready.handle])
    calls = [(r.method, r.path.rsplit("/", 1)[1]) for r in emulator.requests
             if "/containerApps/" in r.path and r.method != "GET"]
    assert calls == [("PUT", name), ("DELETE", name)]
    assert emulator.apps == {} and emulator.wait_no_live_processes() == []
    [seen] = backend.observe([ready.handle])
    assert seen.state == InstanceState.STOPPED and "is gone" in seen.reason
    assert backend.find(None) == []
    backend.close()


def test_a_crashed_learner_app_says_why(emulator: ArmEmulator, tmp_path: Path) -> None:
    backend = learner_backend(emulator, tmp_path)
    handles = backend.place([learner_spec(backend, MINIONS_MAX_LIFETIME_S="never")])
    [result] = wait_ready(backend, handles, 60.0, contract_credentials(backend))
    assert isinstance(result, LaunchError)
    [seen] = backend.observe(handles)
    assert seen.state == InstanceState.FAILED
    assert "its revision is failed" in seen.reason and "exited with code 2" in seen.reason
    backend.stop(handles)
    assert emulator.apps == {}
    backend.close()


def test_an_exposed_port_taken_in_the_environment_is_refused(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    backend = learner_backend(emulator, tmp_path)
    first = backend.place([learner_spec(backend)])
    with pytest.raises(LaunchError, match="ContainerAppExposedPortInUse"):
        backend.place([learner_spec(backend)])
    backend.stop(first)
    assert emulator.apps == {}
    backend.close()


def test_learner_options() -> None:
    with pytest.raises(ConfigError, match="no longer an option") as gone:
        AzureOptions.from_mapping({"learner_address": "10.0.0.4:50051"}, env={})
    assert "FQDN" in gone.value.fix
    with pytest.raises(ConfigError, match="learner_exposed_port"):
        AzureOptions.from_mapping({"learner_kind": "containerapps",
                                   "containerapps_environment_id": "/e",
                                   "learner_exposed_port": 0}, env={})


def test_operations_answer_as_arm_documents(emulator: ArmEmulator, tmp_path: Path) -> None:
    emulator.provision_delay_s = 0.6
    backend = make_backend(emulator, tmp_path)
    [handle] = backend.place([contract_spec(backend)])
    [seen] = backend.observe([handle])   # Pending first, as ACI says, with no address yet
    assert seen.state == InstanceState.PENDING and "Pending" in seen.reason
    assert seen.address is None
    [op] = list(emulator.operations)
    status = [r.path for r in emulator.requests if r.path.endswith(f"/operationStatuses/{op}")]
    assert status and status[0] == (f"/subscriptions/{emulator.subscription}/providers/"
                                    f"Microsoft.ContainerInstance/locations/eastus/"
                                    f"operationStatuses/{op}")
    code, body, _headers = emulator.handle("GET", status[0], "", "Bearer "
                                          "emulator-arm-token-not-a-secret")
    assert code == 200 and body["status"] in ("InProgress", "Succeeded")
    assert set(body) >= {"id", "name", "status", "startTime"} and "error" not in body
    [ready] = wait_ready(backend, [handle], 30.0, contract_credentials(backend))
    assert not isinstance(ready, LaunchError), ready
    backend.stop([handle])
    deletes = [r.path for r in emulator.requests if "/operationResults/" in r.path]
    assert deletes and all("/locations/eastus/operationResults/" in p for p in deletes)
    backend.close()


def test_a_failed_operation_without_an_error_still_gets_a_hint(
        emulator: ArmEmulator, tmp_path: Path) -> None:
    emulator.operation_errors = False      # the status says Failed, and nothing else
    emulator.provisioning_errors.append(
        ("InaccessibleImage", "The image 'minions.azurecr.io/minions:test' is not accessible."))
    backend = make_backend(emulator, tmp_path)
    handles = backend.place([contract_spec(backend)])
    deadline = time.monotonic() + 20
    seen = backend.observe(handles)[0]
    while seen.state != InstanceState.FAILED and time.monotonic() < deadline:
        time.sleep(0.1)
        seen = backend.observe(handles)[0]
    assert seen.state == InstanceState.FAILED
    assert "failed without saying why" in seen.reason and "OperationFailed" in seen.reason
    assert "Failed to pull image" in seen.reason          # the group's own events
    assert "Fix: check backend.azure.image" in seen.reason
    backend.stop(handles)
    backend.close()


def test_the_vcpu_quota_gets_the_vcpu_hint(emulator: ArmEmulator, tmp_path: Path) -> None:
    emulator.core_limit = 1
    backend = make_backend(emulator, tmp_path)
    with pytest.raises(LaunchError) as caught:
        backend.place([replace(contract_spec(backend), resources=Resources(2.0, 1.0))])
    message = str(caught.value)
    assert "ContainerGroupQuotaReached" in message and "'StandardCores' exceeded" in message
    assert "vCPU quota is used up" in message and "--actor-vcpus" in message
    backend.close()


def test_container_apps_sizes_are_listed_pairs(emulator: ArmEmulator, tmp_path: Path) -> None:
    exact = AzureOptions(learner_kind="containerapps", containerapps_environment_id=ENV_ID,
                         gpu_type="T4")
    with pytest.raises(ConfigError, match="not a Container Apps size") as caught:
        aca.aca_size(Resources(4.0, 16.0, 1, "T4"), exact)
    assert "8 vCPU with 56.0Gi" in str(caught.value) and "round_up" in str(caught.value)
    rounded = replace(exact, sizing="round_up")
    assert aca.aca_size(Resources(4.0, 16.0, 1, "T4"), rounded) == (
        Resources(8.0, 60.13, 1, "T4"), "56Gi")
    # no GPU: the Consumption profile's pairs, GB asked -> GiB sent
    assert aca.aca_size(Resources(1.0, 2.0), rounded) == (Resources(1.0, 2.147), "2Gi")
    assert aca.aca_size(Resources(1.0, 2.147), exact) == (Resources(1.0, 2.147), "2Gi")
    with pytest.raises(ConfigError, match=r"1 vCPU with 2 GB \(1.86 GiB\)"):
        aca.aca_size(Resources(1.0, 2.0), exact)
    with pytest.raises(ConfigError, match="larger than") as big:
        aca.aca_size(Resources(5.0, 8.0), rounded)
    assert "0.25 vCPU with 0.5Gi" in big.value.fix and "4 vCPU with 8.0Gi" in big.value.fix
    # exact sizing refuses before anything is created, naming the pair to ask for
    backend = learner_backend(emulator, tmp_path, sizing="exact")
    with pytest.raises(ConfigError, match=r"24 vCPU with 220\.0Gi"):
        backend.place([learner_spec(backend)])
    assert app_puts(emulator) == []
    backend.close()


def test_the_emulator_refuses_what_container_apps_refuses(emulator: ArmEmulator,
                                                          tmp_path: Path) -> None:
    backend = learner_backend(emulator, tmp_path)
    # a real create body, then made invalid by hand
    model = aca.container_app(replace(learner_spec(backend), resources=Resources(
        24.0, 236.223, 1, "A100")), "mn-size", backend.options, 0.0).as_dict()
    path = (f"/subscriptions/{emulator.subscription}/resourceGroups/minions-rg/providers/"
            "Microsoft.App/containerApps/mn-size")

    def refusal(payload: dict[str, Any]) -> ArmError:
        with pytest.raises(ArmError) as caught:
            emulator.handle("PUT", path, json.dumps(payload),
                            "Bearer emulator-arm-token-not-a-secret")
        return caught.value

    container = model["properties"]["template"]["containers"][0]
    container["resources"] = {"cpu": 1.0, "memory": "2.5Gi"}
    error = refusal(model)
    assert (error.status, error.code) == (400, "ContainerAppInvalidResourceTotal")
    assert "[cpu: 24, memory: 220.0Gi]" in error.message
    container["resources"] = {"cpu": 24.0, "memory": "220Gi"}
    emulator.environments["minions-env"].pop("vnetConfiguration")
    error = refusal(model)
    assert (error.status, error.code) == (400, "ContainerAppTcpIngressRequiresVnet")
    assert emulator.apps == {}
    backend.close()


def test_doctor_names_every_missing_learner_option(emulator: ArmEmulator,
                                                   tmp_path: Path) -> None:
    options = AzureOptions.from_mapping({"learner_kind": "containerapps"}, env={})
    names = [e.field.rsplit(".", 1)[-1] for e in options.missing()]
    assert names == ["subscription_id", "resource_group", "image",
                     "containerapps_environment_id"]
    backend = make_backend(emulator, tmp_path, learner_kind="containerapps", doctor_probe=False)
    checks = {c.name: c for c in backend.doctor()}
    missing = checks["option containerapps_environment_id"]
    assert not missing.ok and "containerAppsEnvironmentId" in missing.fix
    assert "MINIONS_AZURE_CONTAINERAPPS_ENVIRONMENT_ID" in missing.fix
    assert checks["resource group"].ok and "GPU learner" not in checks
    with pytest.raises(ConfigError, match="containerapps_environment_id"):
        backend.place([learner_spec(backend)])
    backend.close()
