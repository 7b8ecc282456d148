"""Fixtures of the Azure backend's tests: a local ARM emulator and a backend pointed at it."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from arm_emulator import ArmEmulator, make_backend

from minions_azure import AzureBackend


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[ArmEmulator]:
    arm = ArmEmulator(tmp_path / "arm")
    yield arm
    arm.close()


@pytest.fixture
def azure(emulator: ArmEmulator, tmp_path: Path) -> Iterator[AzureBackend]:
    backend = make_backend(emulator, tmp_path)
    yield backend
    backend.stop(backend.find(None))
    backend.close()
