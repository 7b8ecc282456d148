"""The backend contract, run for real against the local backend."""

from __future__ import annotations

from pathlib import Path

import pytest

from minions.backend import BackendContext, LaunchSpec
from minions.testing.backend_contract import BackendContract, contract_spec
from minions_local import LocalBackend


class TestLocalBackendContract(BackendContract):
    @pytest.fixture
    def backend(self, tmp_path: Path) -> LocalBackend:
        return LocalBackend(BackendContext(runs_root=tmp_path / "runs", run_id="contract"))

    @pytest.fixture
    def broken_spec(self, backend: LocalBackend) -> LaunchSpec:
        return contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")
