"""The run's secrets (token, TLS key and certificate) in AWS Secrets Manager.

RunTask environment overrides can be read back by anyone allowed
`ecs:DescribeTasks`, and they appear in task state-change events. So each
of `LaunchSpec.secrets` is one secret, `minions/<run_id>/<name>` (for
example `minions/run-1/token`, `minions/run-1/tls-key`), tagged with the run
id and the latest expiry of the run's tasks, and the task definition names
it in `containerDefinitions[].secrets` (`{"name": "MINIONS_TOKEN",
"valueFrom": <secret ARN>}`): ECS reads it with the execution role when the
task starts and puts it in the container's environment, and no ECS API
shows the value. (ECS: botocore ecs service-2.json, shapes `Secret` and
`ContainerDefinition.secrets`; "Pass sensitive data to an Amazon ECS
container", https://docs.aws.amazon.com/AmazonECS/latest/developerguide/specifying-sensitive-data.html.
`ContainerOverride` has no `secrets`: a secret cannot come with RunTask.)

Secrets are deleted without a recovery window when the run ends (the
backend's close, after the core stopped everything), and by `minions gc`
for a run that has no live task left, or whose expiry tag is past.
"""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from minions_aws.api import AwsApi, ClientError, error_code

PREFIX = "minions/"
"""Every secret of the backend is named PREFIX + run id + '/' + a short name: the
execution role may read `secret:minions/*` only (infra/aws/minions.yaml)."""
RUN_TAG = "minions:run"
EXPIRES_TAG = "minions:expires-at"
EXPIRY_SLACK_S = 600.0
"""The expiry tag is rewritten only when a placement's expiry passes it by more than
this; a secret counts as expired this long after its tag (so never before a task)."""
GRACE_S = 600.0
"""A secret younger than this is never removed for having no task: its run may be
between CreateSecret and RunTask."""


def short_name(key: str) -> str:
    """MINIONS_TLS_KEY -> tls-key: the last part of the secret's name.

    Secrets Manager names allow ASCII letters, digits and /_+=.@- , 512 at most, and
    should not end in '-' and six characters (botocore secretsmanager service-2.json,
    `CreateSecretRequest.Name`)."""
    return key.removeprefix("MINIONS_").lower().replace("_", "-")


def secret_name(run_id: str, key: str) -> str:
    return f"{PREFIX}{run_id}/{short_name(key)}"


@dataclass
class _RunSecrets:
    arns: dict[str, str]
    """Secret ARN by environment name."""
    values_digest: int
    expires_at: float


def _tags(secret: Mapping[str, Any]) -> dict[str, str]:
    return {str(t.get("Key")): str(t.get("Value")) for t in secret.get("Tags") or []}


def epoch(value: Any) -> float | None:
    """An AWS timestamp (boto3 gives datetimes; some paths give numbers) as epoch seconds."""
    if isinstance(value, dt.datetime):
        return value.timestamp()
    if isinstance(value, int | float):
        return float(value)
    return None


class SecretStore:
    """The Secrets Manager secrets of the runs this backend placed, and gc of the rest."""

    def __init__(self, api: AwsApi) -> None:
        self.api = api
        self._runs: dict[str, _RunSecrets] = {}
        self._lock = threading.Lock()
        self.deleted: list[str] = []
        """Names of the secrets this store deleted (what gc reports)."""

    @property
    def owned(self) -> set[str]:
        """Run ids whose secrets this store created (or took over) in this process."""
        with self._lock:
            return set(self._runs)

    # ------------------------------------------------------------------ create
    def ensure(self, run_id: str, values: Mapping[str, str], expires_at: float
               ) -> dict[str, str]:
        """The secret ARN of each of `values`, by environment name: created (or given the
        new value, when a resumed run brings a new token) once per run and value."""
        digest = hash(tuple(sorted(values.items())))
        with self._lock:
            known = self._runs.get(run_id)
            if known and known.values_digest == digest and set(known.arns) == set(values):
                if expires_at > known.expires_at + EXPIRY_SLACK_S:
                    self._tag(known.arns.values(), run_id, expires_at)
                    known.expires_at = expires_at
                return dict(known.arns)
            arns = {key: self._put(run_id, key, value, expires_at)
                    for key, value in sorted(values.items())}
            self._runs[run_id] = _RunSecrets(arns, digest, expires_at)
            return dict(arns)

    def _put(self, run_id: str, key: str, value: str, expires_at: float) -> str:
        name = secret_name(run_id, key)
        tags = [{"Key": RUN_TAG, "Value": run_id},
                {"Key": EXPIRES_TAG, "Value": str(int(expires_at))}]
        try:
            made = self.api.call("secretsmanager", "create_secret", Name=name,
                                 SecretString=value, Tags=tags,
                                 Description=f"minions run {run_id}: {key} for its ECS tasks")
            return str(made["ARN"])
        except ClientError as exc:
            if error_code(exc) != "ResourceExistsException":
                raise
        # the run's secret exists already (a resumed run): give it this run's value
        put = self.api.call("secretsmanager", "put_secret_value", SecretId=name,
                            SecretString=value)
        self._tag([str(put["ARN"])], run_id, expires_at)
        return str(put["ARN"])

    def _tag(self, arns: Iterable[str], run_id: str, expires_at: float) -> None:
        for arn in arns:
            self.api.call("secretsmanager", "tag_resource", SecretId=arn, Tags=[
                {"Key": RUN_TAG, "Value": run_id},
                {"Key": EXPIRES_TAG, "Value": str(int(expires_at))}])

    # ------------------------------------------------------------------ delete
    def listed(self) -> list[dict[str, Any]]:
        """Every secret of the backend (name under PREFIX, with a run tag)."""
        out: list[dict[str, Any]] = []
        params: dict[str, Any] = {"Filters": [{"Key": "name", "Values": [PREFIX]},
                                              {"Key": "tag-key", "Values": [RUN_TAG]}]}
        while True:
            reply = self.api.call("secretsmanager", "list_secrets", **params)
            for secret in reply.get("SecretList", []):
                run_id = _tags(secret).get(RUN_TAG, "")
                # the name filter is a prefix match and ignores case: keep only ours
                if run_id and str(secret.get("Name", "")).startswith(f"{PREFIX}{run_id}/"):
                    out.append(secret)
            if not reply.get("NextToken"):
                return out
            params["NextToken"] = reply["NextToken"]

    def _delete(self, secret: Mapping[str, Any]) -> None:
        # no recovery window: a resumed run can create the name again at once
        self.api.call("secretsmanager", "delete_secret", SecretId=str(secret["ARN"]),
                      ForceDeleteWithoutRecovery=True)
        with self._lock:
            self.deleted.append(str(secret.get("Name")))

    def delete_runs(self, run_ids: Iterable[str]) -> int:
        """Delete every secret of these runs; how many were deleted."""
        wanted = set(run_ids)
        if not wanted:
            return 0
        gone = [s for s in self.listed() if _tags(s).get(RUN_TAG) in wanted]
        for secret in gone:
            self._delete(secret)
        with self._lock:
            for run_id in wanted:
                self._runs.pop(run_id, None)
        return len(gone)

    def sweep(self, has_live_task: Any, stopped: set[str], keep: set[str],
              now: float | None = None) -> int:
        """gc: delete the secrets of runs not in `keep` that have no live task (those in
        `stopped` at once, others once older than GRACE_S), or whose expiry tag is past by
        EXPIRY_SLACK_S. `has_live_task(run_id) -> bool` asks ECS. How many were deleted."""
        now = time.time() if now is None else now
        by_run: dict[str, list[dict[str, Any]]] = {}
        for secret in self.listed():
            by_run.setdefault(_tags(secret)[RUN_TAG], []).append(secret)
        deleted = 0
        for run_id, found in sorted(by_run.items()):
            if run_id in keep:
                continue
            expiry = max(float(_tags(s).get(EXPIRES_TAG) or "inf") for s in found)
            expired = now > expiry + EXPIRY_SLACK_S
            newest = max(epoch(s.get("LastChangedDate")) or epoch(s.get("CreatedDate"))
                         or now for s in found)
            old = run_id in stopped or now - newest > GRACE_S
            if expired or (old and not has_live_task(run_id)):
                for secret in found:
                    self._delete(secret)
                    deleted += 1
        return deleted
