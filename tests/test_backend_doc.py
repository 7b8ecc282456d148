"""docs/backends.md's whole backend in one file really is one: the contract suite runs on it.

The code block is read from the doc at test time, so the doc cannot drift
from what passes.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

from minions.backend import Backend, BackendContext, LaunchSpec
from minions.testing.backend_contract import BackendContract, contract_spec

DOC = Path(__file__).resolve().parents[1] / "docs" / "backends.md"
SECTION = "## A whole backend in one file"


def example_module(tmp_path: Path) -> ModuleType:
    text = DOC.read_text()
    section = text[text.index(SECTION):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, f"{DOC} has no python block under {SECTION!r}"
    path = tmp_path / "doc_pool_backend.py"
    path.write_text(match.group(1))
    spec = importlib.util.spec_from_file_location("doc_pool_backend", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_the_example_is_short_and_a_backend(tmp_path: Path) -> None:
    module = example_module(tmp_path)
    lines = len(Path(module.__file__ or "").read_text().splitlines())
    assert lines <= 160, f"the doc promises a backend in about 150 lines, it has {lines}"
    assert issubclass(module.PoolBackend, Backend)


class TestDocExampleContract(BackendContract):
    @pytest.fixture
    def backend(self, tmp_path: Path) -> Backend:
        cls = example_module(tmp_path).PoolBackend
        backend: Backend = cls(BackendContext(runs_root=tmp_path / "runs", run_id="doc"))
        yield backend
        backend.stop(backend.find(None))

    @pytest.fixture
    def broken_spec(self, backend: Backend) -> LaunchSpec:
        return contract_spec(backend, MINIONS_IDLE_LIMIT_S="not-a-number")
