"""The run's token and TLS key in Secrets Manager, never in RunTask or DescribeTasks:
real boto3 through the fault proxy (which records what passes) to moto."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from aws_emulator import CLUSTER, DataPlane, FaultProxy, MotoAws, make_backend
from click.testing import CliRunner

from minions.cli import main
from minions.testing.backend_contract import contract_spec, start
from minions_aws import AwsBackend
from minions_aws.secrets import GRACE_S, PREFIX


def run_secrets(moto: MotoAws, run_id: str) -> dict[str, dict[str, Any]]:
    """The secrets named minions/<run_id>/..., by name."""
    listed = moto.client("secretsmanager").list_secrets(
        Filters=[{"Key": "name", "Values": [f"{PREFIX}{run_id}/"]}])["SecretList"]
    return {s["Name"]: s for s in listed if s["Name"].startswith(f"{PREFIX}{run_id}/")}


def test_the_token_and_tls_key_reach_the_task_through_secrets_manager_only(
        tmp_path: Path, aws: dict[str, Any], proxy: FaultProxy, plane: DataPlane,
        moto: MotoAws) -> None:
    backend = make_backend(tmp_path, aws, run_id="secret-run")
    spec = contract_spec(backend)
    token, key = spec.secrets["MINIONS_TOKEN"], spec.secrets["MINIONS_TLS_KEY"]
    # ready = the health check passed with the run's token over TLS to the run's key
    [ready] = start(backend, [spec])
    try:
        arn = ready.handle.private["task_arn"]
        # the runtime got them, from Secrets Manager
        got = plane.environments[arn]
        assert got["MINIONS_TOKEN"] == token and got["MINIONS_TLS_KEY"] == key
        # ...and neither RunTask nor any DescribeTasks answer holds them
        backend.observe([ready.handle])
        recorded = proxy.plan.bodies["RunTask"] + proxy.plan.bodies["DescribeTasks reply"]
        assert proxy.plan.bodies["DescribeTasks reply"]
        for body in recorded:
            text = json.dumps(body)
            assert token not in text and key.splitlines()[1] not in text
        [run_task] = proxy.plan.bodies["RunTask"]
        names = {e["name"] for e in run_task["overrides"]["containerOverrides"][0]["environment"]}
        assert not names & set(spec.secrets)
        # the task definition references them by ARN: minions/<run>/<name>, tagged
        ecs, sm = moto.client("ecs"), moto.client("secretsmanager")
        definition = ecs.describe_task_definition(
            taskDefinition=run_task["taskDefinition"])["taskDefinition"]
        refs = {s["name"]: s["valueFrom"] for s in definition["containerDefinitions"][0]["secrets"]}
        assert set(refs) == set(spec.secrets)
        stored = run_secrets(moto, "secret-run")
        assert set(stored) == {"minions/secret-run/token", "minions/secret-run/tls-key",
                               "minions/secret-run/tls-cert"}
        assert refs["MINIONS_TOKEN"] == stored["minions/secret-run/token"]["ARN"]
        assert sm.get_secret_value(SecretId=refs["MINIONS_TOKEN"])["SecretString"] == token
        tags = {t["Key"]: t["Value"] for t in stored["minions/secret-run/token"]["Tags"]}
        assert tags["minions:run"] == "secret-run"
        assert int(tags["minions:expires-at"]) == int(spec.expires_at)
        assert "secrets" not in json.dumps(ecs.describe_tasks(
            cluster=CLUSTER, tasks=[arn])["tasks"][0].get("overrides", {}))
        # a second placement of the run reuses its secrets and its revision
        [again] = start(backend, [contract_spec(backend)])
        assert proxy.plan.calls["CreateSecret"] == 3
        assert proxy.plan.bodies["RunTask"][1]["taskDefinition"] == run_task["taskDefinition"]
        backend.stop([again.handle])
    finally:
        backend.stop([ready.handle])
        backend.close()
    # the end of the run: the core stopped everything, then close() deleted its secrets
    assert run_secrets(moto, "secret-run") == {}


def test_gc_deletes_the_secrets_a_killed_driver_left(
        tmp_path: Path, aws: dict[str, Any], plane: DataPlane, moto: MotoAws) -> None:
    plane.paused = True
    killed = make_backend(tmp_path, aws, run_id="secret-killed")
    killed.place([contract_spec(killed), contract_spec(killed, role="learner")])
    # the driver dies here: no stop, no close
    assert len(run_secrets(moto, "secret-killed")) == 3
    env = {"MINIONS_AWS_CLUSTER": CLUSTER, "MINIONS_AWS_ENDPOINT_URL": aws["endpoint_url"]}
    runner = CliRunner()
    dry = runner.invoke(main, ["gc", "--backend", "aws", "--run", "secret-killed",
                               "--dry-run"], env=env)
    assert dry.exit_code == 0, dry.output
    assert len(run_secrets(moto, "secret-killed")) == 3, "a dry run deletes nothing"
    gc = runner.invoke(main, ["gc", "--backend", "aws", "--run", "secret-killed"], env=env)
    assert gc.exit_code == 0, gc.output
    assert "2 leftover instance(s) removed" in gc.output
    assert moto.running_tasks("secret-killed") == []
    assert run_secrets(moto, "secret-killed") == {}


def test_secrets_of_a_run_with_no_task_go_after_the_grace_or_expiry(
        tmp_path: Path, aws: dict[str, Any], plane: DataPlane, moto: MotoAws) -> None:
    plane.paused = True
    gone = make_backend(tmp_path, aws, run_id="secret-taskless")
    handles = gone.place([contract_spec(gone)])
    gone.stop(handles)          # its tasks stopped, then the driver died before close()
    live = make_backend(tmp_path, aws, run_id="secret-live")
    mine = live.place([contract_spec(live)])
    try:
        # a fresh secret with no task may be a run between CreateSecret and RunTask: kept
        live.close()
        assert len(run_secrets(moto, "secret-taskless")) == 3
        sweeper: AwsBackend = make_backend(tmp_path, aws, run_id=None)   # type: ignore[arg-type]
        deleted = sweeper.secrets.sweep(lambda run: bool(sweeper.find(run)), set(), set(),
                                        now=time.time() + GRACE_S + 1)
        assert deleted >= 3 and run_secrets(moto, "secret-taskless") == {}
        sweeper.close()
    finally:
        live.stop(mine)
        gone.close()
