"""The backend contract against the AWS backend: real boto3 ECS calls to moto in
server mode, real runtime processes for its tasks, TLS on every call (the backend
serves_public: the suite pins `contract_credentials(backend)`'s certificate)."""

from __future__ import annotations

import pytest

from minions.backend import LaunchSpec
from minions.client import wait_serving
from minions.errors import LaunchError
from minions.testing.backend_contract import (
    BackendContract,
    contract_credentials,
    contract_spec,
    start,
)
from minions_aws import AwsBackend


class TestAwsBackendContract(BackendContract):
    @pytest.fixture
    def broken_spec(self, backend: AwsBackend) -> LaunchSpec:
        # the runtime refuses its settings and exits: the task stops on its own
        return contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")


def test_a_task_serves_tls_only(backend: AwsBackend) -> None:
    credentials = contract_credentials(backend)
    assert backend.serves_public and credentials.tls_cert, "tasks listen on reachable IPs"
    [ready] = start(backend, [contract_spec(backend)])
    try:
        with pytest.raises(LaunchError, match="did not answer its health check"):
            wait_serving(ready.address, credentials.token, 2.0)      # plaintext
    finally:
        backend.stop([ready.handle])
