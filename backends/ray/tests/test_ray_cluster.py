"""A two-node Ray cluster on this machine: a round's actors land on both nodes."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest

from minions.backend import BackendContext, Resources
from minions.testing.backend_contract import contract_credentials, contract_spec, start, tiny_sample
from minions_ray.backend import RayBackend, _loopback_only


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])


def _runtime_actor_pids() -> list[int]:
    out = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(
                    b"ray::RuntimeActor"):
                out.append(int(proc.name))
        except OSError:
            continue
    return out


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[object]:
    from ray.cluster_utils import Cluster

    _loopback_only()  # both nodes on 127.0.0.1, the only address tests may use
    c = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 2, "include_dashboard": False, "object_store_memory": 128 * 2**20})
    c.add_node(num_cpus=2, object_store_memory=128 * 2**20)
    try:
        yield c
    finally:
        c.shutdown()


@pytest.mark.timeout(240)
def test_a_round_lands_on_both_nodes(cluster: object, tmp_path: Path) -> None:
    import ray

    backend = RayBackend(BackendContext(tmp_path / "runs", {"address": cluster.address},
                                        run_id="two-nodes"))
    spec = dataclasses.replace(contract_spec(backend), resources=Resources(1.0, 0.25))
    try:
        ready = start(backend, [spec] * 4, timeout_s=180)
        nodes = [n for n in ray.nodes() if n["Alive"]]
        assert len(nodes) == 2 and {n["NodeManagerAddress"] for n in nodes} == {"127.0.0.1"}
        raylets = {n.all_processes["raylet"][0].process.pid
                   for n in cluster.list_all_nodes()}
        per_raylet = sorted(sum(_ppid(p) == r for p in _runtime_actor_pids()) for r in raylets)
        assert per_raylet == [2, 2], f"4 one-CPU actors on two 2-CPU nodes: {per_raylet}"
        assert all(r.address.startswith("127.0.0.1:") for r in ready)
        assert tiny_sample(ready[-1], contract_credentials(backend)) == 16
        assert len(backend.find("two-nodes")) == 4
        backend.stop([r.handle for r in ready])
        assert backend.find("two-nodes") == []
    finally:
        backend.stop(backend.find(None))
        backend.close()
    assert _runtime_actor_pids() == [], "no runtime actor is left after stop"
