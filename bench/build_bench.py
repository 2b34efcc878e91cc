"""``twin fmu build`` with and without the compiled native loaders in the cache folder (``twin bench``:
``fmu_build_s_cold``, ``fmu_build_s_cached``, ``fmu_build_cold_over_cached_ratio``).

Each round builds the FMI 2.0 FMUs, HLTST.ssp and HLTST.fmu (``build_all(..., system=True)``, what ``twin fmu
build`` does) twice, in turn: into a fresh cache folder (``XDG_CACHE_HOME``: the loaders are compiled, as on a first
build) and into a cache folder that already holds them (``twin.fmu.native``'s loader cache). Wall clock of the
whole build (most of it is the build process and the compilers), fastest round; both builds must give the same
bytes.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from unittest import mock

from twin.fmu.build import build_all


def _build(out: Path, cache: Path) -> tuple[float, dict[str, bytes]]:
    with mock.patch.dict(os.environ, {"XDG_CACHE_HOME": str(cache)}):
        t0 = time.perf_counter()
        paths = build_all(out, system=True)
        wall = time.perf_counter() - t0
    return wall, {name: Path(p).read_bytes() for name, p in paths.items()}


def bench_fmu_build(quick: bool = False) -> dict:
    rounds = 2 if quick else 3
    cold, cached = [], []
    with tempfile.TemporaryDirectory(prefix="twin-build-bench-") as d:
        d = Path(d)
        warm = d / "warm-cache"
        _build(d / "prime", warm)                      # the loaders into the warm cache
        for i in range(rounds):
            t_cold, a = _build(d / f"cold-{i}", d / f"cold-cache-{i}")
            t_cached, b = _build(d / f"cached-{i}", warm)
            if a != b:
                raise AssertionError("the build with cached loaders differs from the compiled one")
            cold.append(t_cold)
            cached.append(t_cached)
    return {"fmu_build_s_cold": min(cold), "fmu_build_s_cached": min(cached),
            "fmu_build_cold_over_cached_ratio": min(cold) / min(cached)}


if __name__ == "__main__":
    import json

    print(json.dumps(bench_fmu_build(), indent=2))
