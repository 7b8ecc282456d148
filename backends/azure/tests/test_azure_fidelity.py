"""Issue 12, Azure (ACI): sizes, names, tags, pacing, doctor, and an emulator as strict as ARM.

The rules and their sources are in minions_azure/aci.py, minions_azure/arm.py
and arm_emulator.py (the emulator's rules are written from the docs, not from
the backend's code, so a backend bug does not pass by agreeing with itself).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import requests
from arm_emulator import ACI_API_VERSION, ARM_TOKEN, GROUP_NAME, ArmEmulator, make_backend
from hypothesis import given, settings
from hypothesis import strategies as st

from minions.backend import LaunchSpec, Resources
from minions.errors import ConfigError, LaunchError
from minions.testing.backend_contract import contract_spec
from minions_azure import AzureBackend, aci
from minions_azure.arm import CreatePacer, Pacer, create_pacer, delete_pacer
from minions_azure.config import AzureOptions

CLI = [sys.executable, "-m", "minions.cli"]


class FakeClock:
    """A clock that moves only when the pacer sleeps."""

    def __init__(self) -> None:
        self.now = 1000.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def puts(emulator: ArmEmulator) -> list[dict[str, Any]]:
    return [json.loads(r.body) for r in emulator.requests
            if r.method == "PUT" and "/containerGroups/" in r.path]


# ---------------------------------------------------------------------- 2. sizes
def test_aci_sizes_are_checked_or_rounded_up() -> None:
    exact, round_up = AzureOptions(), AzureOptions(sizing="round_up")
    assert aci.aci_size(Resources(1.0, 1.5), exact) == Resources(1.0, 1.5)
    assert aci.aci_size(Resources(4.0, 16.0), exact) == Resources(4.0, 16.0)
    assert aci.aci_size(Resources(0.1, 0.1), exact) == Resources(0.1, 0.1)
    with pytest.raises(ConfigError, match=r"1\.33 vCPU .* not an ACI size.*1\.4 vCPU .*"
                                          r"round_up") as odd:
        aci.aci_size(Resources(1.33, 1.5), exact)
    assert "0.1-4 vCPU and 0.1-16 GB, each in 0.1 steps" in odd.value.fix
    assert aci.aci_size(Resources(1.33, 1.05), round_up) == Resources(1.4, 1.1)
    for too_big in (Resources(8.0, 32.0), Resources(4.0, 16.1), Resources(4.05, 1.0)):
        for options in (exact, round_up):
            with pytest.raises(ConfigError, match="larger than one ACI container group") as big:
                aci.aci_size(too_big, options)
            assert "valid sizes: 0.1-4 vCPU" in big.value.fix
    larger = AzureOptions(max_group_vcpus=16, max_group_memory_gb=64)  # a region that allows it
    assert aci.aci_size(Resources(8.0, 32.0), larger) == Resources(8.0, 32.0)
    with pytest.raises(ConfigError, match="sizing"):
        AzureOptions.from_mapping({"sizing": "nearest"}, env={})


@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, 4.0), st.floats(0.01, 16.0))
def test_a_rounded_size_is_valid_and_covers_the_ask(vcpus: float, memory_gb: float) -> None:
    sized = aci.aci_size(Resources(vcpus, memory_gb), AzureOptions(sizing="round_up"))
    assert sized.vcpus >= vcpus - 1e-9 and sized.memory_gb >= memory_gb - 1e-9
    assert sized.vcpus - vcpus < 0.1 + 1e-9 or sized.vcpus == 0.1
    for value in (sized.vcpus, sized.memory_gb):
        assert abs(value * 10 - round(value * 10)) < 1e-9 and value >= 0.1
    assert aci.aci_size(sized, AzureOptions()) == sized      # the rounded size is exact


def test_the_backend_runs_and_bills_the_rounded_size(emulator: ArmEmulator,
                                                     tmp_path: Path) -> None:
    backend = make_backend(emulator, tmp_path, sizing="round_up")
    try:
        assert backend.billed_resources(Resources(1.33, 1.05)) == Resources(1.4, 1.1)
        assert backend.billed_resources(Resources(1.0, 2.5, 1, "T4")) == Resources(
            1.0, 2.5, 1, "T4")                       # a GPU learner: Container Apps bills it
        spec = replace(contract_spec(backend), resources=Resources(1.33, 1.05))
        [handle] = backend.place([spec])
        [body] = puts(emulator)
        requested = body["properties"]["containers"][0]["properties"]["resources"]["requests"]
        assert requested == {"cpu": 1.4, "memoryInGB": 1.1}
        assert handle.resources == Resources(1.4, 1.1)      # the ledger bills the handle
        [found] = backend.find(spec.run_id)
        assert found.resources == Resources(1.4, 1.1)
        backend.stop([handle])
        with pytest.raises(ConfigError, match="larger than one ACI container group"):
            backend.place([replace(spec, resources=Resources(8.0, 32.0))])
        assert len(puts(emulator)) == 1              # refused before any call to ARM
    finally:
        backend.close()
    exact = make_backend(emulator, tmp_path)
    try:
        with pytest.raises(ConfigError, match=r"run\.actor_vcpus.*not an ACI size"):
            exact.place([replace(contract_spec(exact), resources=Resources(1.33, 1.0))])
    finally:
        exact.close()


# ---------------------------------------------------------------------- 3. names and tags
def test_a_hyphen_at_the_cut_does_not_make_a_double_hyphen(emulator: ArmEmulator,
                                                           tmp_path: Path) -> None:
    run_id = "a" * 35 + "-b"                   # the 36th cleaned character is "-"
    name = aci.group_name(run_id, "actor")
    assert "--" not in name and GROUP_NAME.match(name), name
    backend = make_backend(emulator, tmp_path, run_id=run_id)
    try:
        [handle] = backend.place([contract_spec(backend)])   # the emulator refuses "--"
        backend.stop([handle])
    finally:
        backend.close()


@settings(max_examples=500, deadline=None)
@given(st.text(max_size=120), st.sampled_from(["actor", "learner", "-", "Ä", ""]))
def test_every_run_id_gives_a_valid_group_name(run_id: str, role: str) -> None:
    name = aci.group_name(run_id, role)
    assert GROUP_NAME.match(name), name
    assert len(aci.group_name(run_id[:12], role)[:32]) <= 32     # the job's cut stays valid
    assert GROUP_NAME.match(aci.group_name(run_id[:12], role)[:32])


@settings(max_examples=200, deadline=None)
@given(st.text(min_size=0, max_size=600), st.text(min_size=0, max_size=600))
def test_tag_values_fit_arm_and_stay_distinct(a: str, b: str) -> None:
    assert len(aci.tag_value(a)) <= 256
    assert aci.tag_value(a) == a or len(a) > 256
    if a != b:
        assert aci.tag_value(a) != aci.tag_value(b)


def test_a_long_run_id_is_tagged_within_the_limit_and_found(emulator: ArmEmulator,
                                                            tmp_path: Path) -> None:
    run_id = "run-" + "x" * 296
    backend = make_backend(emulator, tmp_path, run_id=run_id)
    try:
        [handle] = backend.place([contract_spec(backend)])   # the emulator refuses > 256
        [body] = puts(emulator)
        assert all(len(v) <= 256 for v in body["tags"].values())
        [found] = backend.find(run_id)
        assert found.instance_id == handle.instance_id and found.run_id == run_id
        assert backend.find("run-" + "x" * 295 + "y") == []
        backend.stop([handle])
    finally:
        backend.close()


# ---------------------------------------------------------------------- 4. pacing
def test_creates_are_paced_per_hour_and_per_five_minutes() -> None:
    clock = FakeClock()
    pacer = create_pacer(AzureOptions(create_spacing_s=0.0), clock=clock, sleep=clock.sleep)
    for _ in range(100):
        pacer.acquire()
    assert clock.slept == []
    with pytest.raises(LaunchError, match=r"100 container group creates in the last 300 s "
                                          r"is the limit .*allowed in 300 s"):
        pacer.acquire()                        # a 300 s wait is past max_wait_s: refused
    clock.now += 290.0
    pacer.acquire()                            # 10 s: waited for
    assert clock.slept == [pytest.approx(10.0)]
    # the hourly window: 300 creates; with room in 5 minutes it still holds
    hourly = CreatePacer(3, 3600.0, 0.0, max_wait_s=30.0, more_windows=((2, 300.0),),
                         clock=clock, sleep=clock.sleep)
    for _ in range(2):
        hourly.acquire()
    clock.now += 300.0
    hourly.acquire()
    clock.now += 300.0
    with pytest.raises(LaunchError, match="3 container group creates in the last 3600 s"):
        hourly.acquire()


def test_deletes_are_paced_and_wait_instead_of_failing() -> None:
    clock = FakeClock()
    pacer = delete_pacer(AzureOptions(), clock=clock, sleep=clock.sleep)
    for _ in range(100):
        pacer.acquire()
    pacer.acquire()                            # the 101st waits for the 5-minute window
    assert clock.slept == [pytest.approx(300.0)]
    for _ in range(199):
        pacer.acquire()
    assert clock.now - 1000.0 < 3600.0          # 300 in the hour, then the hourly window
    before = clock.now
    pacer.acquire()
    assert clock.now >= 1000.0 + 3600.0 and clock.now > before


def test_the_backend_paces_its_deletes(azure: AzureBackend, emulator: ArmEmulator) -> None:
    clock = FakeClock()
    azure.delete_pacer = Pacer([(2, 300.0)], 0.0, None, "container group deletes",
                               clock=clock, sleep=clock.sleep)
    handles = azure.place([contract_spec(azure)] * 3)
    azure.stop(handles)
    assert clock.slept == [pytest.approx(300.0)]
    assert sum(r.method == "DELETE" for r in emulator.requests) == 3


# ---------------------------------------------------------------------- 6. doctor
def test_doctor_with_nothing_set_names_every_missing_option_once(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("MINIONS_AZURE_", "AZURE_", "IDENTITY_", "MSI_"))}
    env["HOME"] = str(tmp_path)                # no az CLI cache or login of this machine
    started = time.monotonic()
    bare = subprocess.run([*CLI, "doctor", "--backend", "azure"], capture_output=True,
                          text=True, timeout=120, env=env, cwd=tmp_path)
    out = bare.stdout + bare.stderr
    assert bare.returncode == 1, out
    for name in ("subscription_id", "resource_group", "image"):
        assert bare.stdout.count(f"FAIL option {name}:") == 1, out
        assert bare.stdout.count(f"MINIONS_AZURE_{name.upper()}") == 1, out
    credential = [line for line in bare.stdout.splitlines() if "credentials" in line]
    assert len(credential) == 1 and credential[0].startswith("FAIL credentials"), out
    assert len(credential[0]) < 200, credential
    assert "fix: az login" in bare.stdout
    assert "Traceback" not in out and "Attempted credentials" not in out, out
    assert "EnvironmentCredential" not in out, out
    assert time.monotonic() - started < 60


# ---------------------------------------------------------------------- 5. the emulator
def _valid_body() -> dict[str, Any]:
    """A container group's PUT body as the SDK sends it."""
    options = AzureOptions(image="minions.azurecr.io/minions:test")
    group = aci.container_group(_bare_spec(), "probe", options, time.time(),
                                command=["python", "-c", "pass"])
    return dict(group.serialize())


def _bare_spec() -> LaunchSpec:
    return LaunchSpec(run_id="raw", role="actor", resources=Resources(1.0, 1.0),
                      environment={}, secrets={}, expires_at=time.time() + 60)


def _put(emulator: ArmEmulator, name: str, body: Any,
         api_version: str | None = ACI_API_VERSION) -> requests.Response:
    url = (f"{emulator.endpoint}/subscriptions/{emulator.subscription}/resourceGroups/"
           f"minions-rg/providers/Microsoft.ContainerInstance/containerGroups/{name}")
    params = {"api-version": api_version} if api_version is not None else {}
    return requests.put(url, params=params, json=body, timeout=10, verify=str(emulator.ca_file),
                        headers={"Authorization": f"Bearer {ARM_TOKEN}"})


def _with(body: dict[str, Any], path: list[Any], value: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(body))
    place = out
    for key in path[:-1]:
        place = place[key]
    if value is _DROP:
        del place[path[-1]]
    else:
        place[path[-1]] = value
    return out


_DROP = object()
REQUESTS = ["properties", "containers", 0, "properties", "resources", "requests"]
BROKEN: list[tuple[str, str, Any, str | None, str]] = [
    ("wrong api-version", "ok-name", None, "2019-12-01", "InvalidApiVersionParameter"),
    ("no api-version", "ok-name", None, None, "MissingApiVersionParameter"),
    ("double hyphen", "bad--name", None, ACI_API_VERSION, "InvalidContainerGroupName"),
    ("capitals", "Bad-Name", None, ACI_API_VERSION, "InvalidContainerGroupName"),
    ("leading hyphen", "-bad", None, ACI_API_VERSION, "InvalidContainerGroupName"),
    ("64 characters", "a" * 64, None, ACI_API_VERSION, "InvalidContainerGroupName"),
    ("no osType", "ok-name", (["properties", "osType"], _DROP), ACI_API_VERSION,
     "InvalidRequestContent"),
    ("restartPolicy", "ok-name", (["properties", "restartPolicy"], "Sometimes"),
     ACI_API_VERSION, "InvalidRequestContent"),
    ("osType", "ok-name", (["properties", "osType"], "Plan9"), ACI_API_VERSION,
     "InvalidRequestContent"),
    ("8 vCPU", "ok-name", ([*REQUESTS, "cpu"], 8.0), ACI_API_VERSION,
     "ResourceRequestsNotSupported"),
    ("32 GB", "ok-name", ([*REQUESTS, "memoryInGB"], 32.0), ACI_API_VERSION,
     "ResourceRequestsNotSupported"),
    ("1.33 vCPU", "ok-name", ([*REQUESTS, "cpu"], 1.33), ACI_API_VERSION,
     "InvalidContainerResourceRequest"),
    ("a 257-character tag", "ok-name", (["tags", "minions-run"], "r" * 257), ACI_API_VERSION,
     "InvalidTag"),
]


@pytest.mark.parametrize(("case", "name", "change", "api_version", "code"), BROKEN,
                         ids=[b[0] for b in BROKEN])
def test_the_emulator_refuses_what_arm_refuses(emulator: ArmEmulator, case: str, name: str,
                                               change: Any, api_version: str | None,
                                               code: str) -> None:
    body = _valid_body()
    if change is not None:
        body = _with(body, *change)
    answer = _put(emulator, name, body, api_version)
    assert answer.status_code == 400, (case, answer.text)
    error = answer.json()["error"]
    assert error["code"] == code and error["message"], (case, error)
    assert emulator.groups == {}


def test_the_emulator_takes_a_valid_raw_request_and_the_sdks(emulator: ArmEmulator,
                                                             tmp_path: Path) -> None:
    answer = _put(emulator, "ok-name", _valid_body())
    assert answer.status_code == 201, answer.text
    on_failure = _with(_valid_body(), ["properties", "restartPolicy"], "onfailure")
    assert _put(emulator, "ok-name-2", on_failure).status_code == 201   # enums: any case
    backend = make_backend(emulator, tmp_path)
    try:                                       # the SDK's own requests: create, get, list,
        [handle] = backend.place([contract_spec(backend)])      # usage, logs, delete
        [seen] = backend.observe([handle])
        assert seen.state is not None
        assert backend.quota()["ContainerGroups"][0] == 3
        backend.stop(backend.find(None))
        assert "ok-name" not in {k.split("/")[1] for k in emulator.groups}
    finally:
        backend.close()
