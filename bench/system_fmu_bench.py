"""HLTST.fmu (the whole system as one FMU: the FMU Manipulation Toolbox's container) stepped in fmpy beside our
master on the same scenario (``twin bench``: ``system_fmu_over_master_ratio``).

The scenario is the shipped ``trajectory_demo`` (7 s, 7000 steps of 1 ms; ``--quick``: its first 2000), run as
``twin run`` runs it (``system_run.trajectory_schedule``). Our master: set the inputs of the step, ``step``, the
table's four angles from its values. HLTST.fmu in fmpy: set the inputs (one ``fmi2SetReal``), ``fmi2DoStep``, the
four angles (one ``fmi2GetReal``). Both are the thread's CPU time of the step loop (the container calls the six
FMUs in the calling thread), rounds taken in turn, fastest round; both runs must give the same angles bit for bit.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from twin.fmu.build import ROOT
from twin.fmu.system_fmu import build_system_fmu
from twin.runner.experiment.scenario import load_scenario
from twin.runner.experiment.system_run import run_master, run_system_fmu, trajectory_schedule
from twin.runner.experiment.twin_system import ensure_fmus


def bench_system_fmu(quick: bool = False, rounds: int = 3) -> dict:
    paths = ensure_fmus()
    schedule = trajectory_schedule(load_scenario(ROOT / "scenarios" / "trajectory_demo.toml"))
    if quick:
        schedule.n_steps = min(schedule.n_steps, 2000)
    with tempfile.TemporaryDirectory() as d:
        fmu = Path(d) / "HLTST.fmu"
        build_system_fmu(fmu, paths, 2)
        ours, theirs = [], []
        for _ in range(rounds):
            a = run_master(paths["HLTST"], schedule)
            b = run_system_fmu(fmu, schedule)
            ours.append(a["step_cpu_s"])
            theirs.append(b["step_cpu_s"])
    same = all(np.array_equal(a["values"][k].view(np.uint64), b["values"][k].view(np.uint64)) for k in a["values"])
    n = schedule.n_steps
    return {"system_fmu_step_us": min(theirs) / n * 1e6, "system_fmu_master_step_us": min(ours) / n * 1e6,
            "system_fmu_over_master_ratio": min(theirs) / min(ours), "system_fmu_same_numbers": bool(same),
            "system_fmu_steps": n}
