"""Instance start (place to Ready, one instance, median of 5) on Ray and local backends."""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

from minions.backend import BackendContext
from minions.testing.backend_contract import contract_spec, start
from minions_local import LocalBackend
from minions_ray.backend import RayBackend


def starts(backend: object, n: int = 5) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.monotonic()
        [ready] = start(backend, [contract_spec(backend)], timeout_s=120)  # type: ignore[arg-type]
        out.append(time.monotonic() - t0)
        backend.stop([ready.handle])  # type: ignore[attr-defined]
    return out


def main() -> None:
    root = Path(tempfile.mkdtemp()) / "runs"
    for cls in (LocalBackend, RayBackend):
        backend = cls(BackendContext(runs_root=root, run_id="bench"))
        t0 = time.monotonic()
        if isinstance(backend, RayBackend):
            backend._connect()
        up = time.monotonic() - t0
        times = starts(backend)
        backend.close()
        print(f"{cls.name}: connect {up:.2f} s, place->Ready median "
              f"{statistics.median(times):.2f} s ({', '.join(f'{t:.2f}' for t in times)})")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
