"""HLTST.fmu (the whole system as one FMU: the FMU Manipulation Toolbox's container) stepped in fmpy beside our
master on the same scenario (``twin bench``: ``system_fmu_over_master_ratio``).

The scenario is the shipped ``trajectory_demo`` (7 s, 7000 steps of 1 ms; ``--quick``: its first 2000), run as
``twin run`` runs it (``system_run.trajectory_schedule``). Our master: set the inputs of the step, ``step``, the
table's four angles from its values. HLTST.fmu in fmpy: set the inputs (one ``fmi2SetReal``), ``fmi2DoStep``, the
four angles (one ``fmi2GetReal``). Both are the thread's CPU time of the step loop (the container calls the six
FMUs in the calling thread), rounds taken in turn, fastest round; both runs must give the same angles bit for bit.

A third run, reported beside them (``system_fmu_step_us_cache_off``, ``system_fmu_cache_off_over_on_ratio``):
HLTST.fmu with the native loader's value cache off (``HLTST_FMU_VALUE_CACHE=0``: each of the container's
one-value Sets and Gets a call into Python, as before the cache), in the same rounds, with the same numbers.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from unittest import mock

import numpy as np

from twin.fmu.common import ROOT
from twin.fmu.system_fmu import build_system_fmu
from twin.runner.inputs.scenario import load_scenario
from twin.runner.experiments.system_run import run_master, run_system_fmu, trajectory_schedule
from twin.runner.session.twin_system import ensure_fmus


def _value_cache(on: bool):
    """HLTST_FMU_VALUE_CACHE for the instances created inside (the loader reads it at instantiation)."""
    return mock.patch.dict(os.environ, {"HLTST_FMU_VALUE_CACHE": "1" if on else "0"})


def _same(a: dict, b: dict) -> bool:
    return all(np.array_equal(a["values"][k].view(np.uint64), b["values"][k].view(np.uint64)) for k in a["values"])


def bench_system_fmu(quick: bool = False, rounds: int = 3) -> dict:
    paths = ensure_fmus()
    schedule = trajectory_schedule(load_scenario(ROOT / "scenarios" / "trajectory_demo.toml"))
    if quick:
        schedule.n_steps = min(schedule.n_steps, 2000)
    with tempfile.TemporaryDirectory() as d:
        fmu = Path(d) / "HLTST.fmu"
        build_system_fmu(fmu, paths, 2)
        ours, theirs, uncached = [], [], []
        for _ in range(rounds):
            with _value_cache(True):
                a = run_master(paths["HLTST"], schedule)
                b = run_system_fmu(fmu, schedule)
            with _value_cache(False):
                c = run_system_fmu(fmu, schedule)
            ours.append(a["step_cpu_s"])
            theirs.append(b["step_cpu_s"])
            uncached.append(c["step_cpu_s"])
    n = schedule.n_steps
    return {"system_fmu_step_us": min(theirs) / n * 1e6, "system_fmu_master_step_us": min(ours) / n * 1e6,
            "system_fmu_over_master_ratio": min(theirs) / min(ours),
            "system_fmu_same_numbers": bool(_same(a, b) and _same(a, c)), "system_fmu_steps": n,
            "system_fmu_step_us_cache_off": min(uncached) / n * 1e6,
            "system_fmu_cache_off_over_on_ratio": min(uncached) / min(theirs)}
