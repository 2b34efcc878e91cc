"""Running an SSP, or one FMU, in the independent FMI masters libcosimpy (OSP libcosim) and ecospy (Ecos).

Used by the cross-check tests and the benchmarks. For an SSP both apply its first parameter set; unconnected
inputs are set before the run (libcosim: initial values; Ecos: after init, before the first step). One FMU (the
system as one FMU, HLTST.fmu) is one slave / model of its own. Knows FMI only.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from unittest import mock


def run_libcosim(ssp: Path, inputs: dict, stop_s: float, step_s: float, read: list[tuple[str, str]]) -> dict:
    """Simulate ``ssp`` to ``stop_s`` in libcosim; returns {"values": {(inst, var): value}, "wall_s", "steps"}."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    step_ns = int(round(step_s * 1e9))
    ex = CosimExecution.from_ssp_file(str(ssp), step_size=step_ns)
    index = {s.name.decode(): s.index for s in ex.slave_infos()}
    refs = {name: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for name, i in index.items()}
    for (inst, var), value in inputs.items():
        ex.real_initial_value(index[inst], refs[inst][var], float(value))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    n = int(round(stop_s / step_s))
    t0 = time.perf_counter()
    ex.simulate_until(n * step_ns)
    wall = time.perf_counter() - t0
    values = {}
    for inst, var in read:
        values[(inst, var)] = obs.last_real_values(index[inst], [refs[inst][var]])[0]
    return {"values": values, "wall_s": wall, "steps": n}


def _run_ecos(make_sim, parameter_set: str, inputs: dict[str, float], stop_s: float, step_s: float,
              read: list[str]) -> dict:
    """Run the Ecos simulation ``make_sim()`` (``parameter_set`` applied at initialisation, ``inputs`` set after
    it, before the first step; names ``model::variable``) to ``stop_s``; {"values": {name: value}, "wall_s",
    "steps"}. Ecos unpacks an SSP into ``$TMPDIR/ecos_ssp_<uuid>`` and leaves it there after ``terminate``: for
    the run, ``TMPDIR`` names a folder of our own, removed afterwards with whatever Ecos put into it (the
    variable is the process's: the callers run Ecos in a process of its own)."""
    with tempfile.TemporaryDirectory(prefix="hltst-ecos-", ignore_cleanup_errors=True) as scratch, \
            mock.patch.dict(os.environ, {"TMPDIR": scratch}):
        sim = make_sim()
        try:
            sim.init(parameter_set=parameter_set)
            for name, value in inputs.items():
                sim.set_real(name, float(value))
            n = int(round(stop_s / step_s))
            t0 = time.perf_counter()
            sim.step(n)
            wall = time.perf_counter() - t0
            values = {name: sim.get_real(name) for name in read}
        finally:
            sim.terminate()
    return {"values": values, "wall_s": wall, "steps": n}


def run_ecos(ssp: Path, inputs: dict, stop_s: float, step_s: float, read: list[tuple[str, str]]) -> dict:
    """Simulate ``ssp`` to ``stop_s`` in Ecos; same return value as ``run_libcosim``."""
    from ecospy.EcosSimulation import EcosSimulation

    r = _run_ecos(lambda: EcosSimulation(step_size=step_s, ssp_path=str(ssp)), "default",
                  {f"{inst}::{var}": value for (inst, var), value in inputs.items()}, stop_s, step_s,
                  [f"{inst}::{var}" for inst, var in read])
    r["values"] = {(inst, var): r["values"][f"{inst}::{var}"] for inst, var in read}
    return r


def run_libcosim_fmu(fmu: Path, parameters: dict, inputs: dict, stop_s: float, step_s: float,
                     read: list[str]) -> dict:
    """Simulate one FMU (``fmu``, one libcosim slave named after its file) to ``stop_s``; ``parameters`` and
    ``inputs`` (variable name -> value; an int is an Integer) are libcosim initial values. Returns
    {"values": {name: value}, "wall_s", "steps"}."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    step_ns = int(round(step_s * 1e9))
    ex = CosimExecution.from_step_size(step_size=step_ns)
    index = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmu), instance_name=Path(fmu).stem))
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(index)}
    for name, value in {**parameters, **inputs}.items():
        if isinstance(value, int) and not isinstance(value, bool):
            ex.integer_initial_value(index, refs[name], value)
        else:
            ex.real_initial_value(index, refs[name], float(value))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    n = int(round(stop_s / step_s))
    t0 = time.perf_counter()
    ex.simulate_until(n * step_ns)
    wall = time.perf_counter() - t0
    values = {name: obs.last_real_values(index, [refs[name]])[0] for name in read}
    return {"values": values, "wall_s": wall, "steps": n}


def run_ecos_fmu(fmu: Path, parameters: dict, inputs: dict, stop_s: float, step_s: float, read: list[str]) -> dict:
    """Simulate one FMU in Ecos (one model named after its file); ``parameters`` as its parameter set (applied at
    initialisation), ``inputs`` set after initialisation, before the first step. Same return as
    ``run_libcosim_fmu``."""
    from ecospy.EcosSimulation import EcosSimulation
    from ecospy.EcosSimulationStructure import EcosSimulationStructure

    name = Path(fmu).stem
    structure = EcosSimulationStructure()
    structure.add_model(name, Path(fmu))
    structure.add_parameter_set("p", {f"{name}::{k}": v for k, v in parameters.items()})
    r = _run_ecos(lambda: EcosSimulation(step_size=step_s, structure=structure), "p",
                  {f"{name}::{var}": value for var, value in inputs.items()}, stop_s, step_s,
                  [f"{name}::{var}" for var in read])
    r["values"] = {var: r["values"][f"{name}::{var}"] for var in read}
    return r
