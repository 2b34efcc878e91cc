"""A trajectory scenario through HLTST.fmu (the whole system as one FMU) in fmpy, the way ``twin run`` runs it.

The protocol is the runner's (``TwinSession`` and ``campaign.run_trajectory``), as a ``Schedule``: the session's
parameters (``session_parameters``, under HLTST.fmu's names) set in Initialization Mode, the payload set as an
input after initialisation, each point's targets from the first step at or after its time, each fault injected
before the first step at or after its time (``step_with_faults``), one ``doStep(k·h, h)`` per step, until the
last point has been held for ``hold_s`` (at least 0.5 s). What the runner does on top of the FMUs, its fault
reactions (a hold when a layer's cylinders diverge, a stop on a lost or stuck inclinometer), is not in the FMU:
with such a fault the two runs part where the runner reacts.

Used by the test that compares HLTST.fmu with the log of ``twin run`` step by step, and by ``twin bench``.
"""
from __future__ import annotations

import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.control import Controller
from ...fmu.ssp import connections
from ...fmu.system_fmu import exposed_name
from ..inputs.faults import Fault
from ..inputs.scenario import Scenario
from ..session.twin_system import session_parameters

#: what ``run_system_fmu`` reads by default: the table's true and measured angles
TABLE_ANGLES = ("pitch_rad", "roll_rad", "pitch_measured_rad", "roll_measured_rad")


@dataclass
class Schedule:
    """A single-session run: ``n_steps`` steps of ``step_s``; ``events[k]``: the (instance, variable, value)
    inputs set at time k·step_s, before the step from there; ``parameters``: instance -> {name: value}."""

    step_s: float
    n_steps: int
    parameters: dict
    events: dict = field(default_factory=dict)

    def add(self, k: int, instance: str, variable: str, value: float) -> None:
        self.events.setdefault(k, []).append((instance, variable, float(value)))


def trajectory_schedule(scenario: Scenario) -> Schedule:
    """The steps and inputs of ``twin run`` on the trajectory ``scenario`` (its loops, on the same float times)."""
    if scenario.kind != "trajectory":
        raise ValueError(f"a trajectory scenario is needed, got kind {scenario.kind!r}")
    controller = Controller.from_section(scenario.controller["mode"], scenario.controller)
    h = float(scenario.run["step_s"])
    sched = Schedule(h, 0, session_parameters(scenario.plant_params(), controller, scenario.table))
    sched.add(0, "table", "payload_kg", scenario.load["payload_kg"])
    faults = sorted((Fault(**f) for f in scenario.faults), key=lambda f: f.time_s)
    k = 0

    def step():
        nonlocal k
        while faults and k * h >= faults[0].time_s - 1e-12:   # the master's time: step_index · h
            f = faults.pop(0)
            sched.add(k, f.instance, f.port, f.port_value)
        k += 1

    points = scenario.experiment["points"]
    for i, (t, p, r) in enumerate(points):
        while k * h < t - 1e-12:
            step()
        sched.add(k, "compensator", "target_pitch_rad", math.radians(p))
        sched.add(k, "compensator", "target_roll_rad", math.radians(r))
        end = points[i + 1][0] if i + 1 < len(points) else t + max(scenario.run["hold_s"], 0.5)
        while k * h < end - 1e-12:
            step()
    sched.n_steps = k
    return sched


def _named_parameters(schedule: Schedule, names) -> dict[str, object]:
    """HLTST.fmu name -> value of the schedule's parameters; the inputs that a connection feeds are left out
    (the link sets them before the instance leaves initialisation), and a shared parameter must agree."""
    linked = {(b, cb) for _a, _ca, b, cb in connections()}
    out = {}
    for inst, params in schedule.parameters.items():
        for var, value in params.items():
            name = exposed_name(inst, var, names)
            if name is None:
                if (inst, var) in linked:
                    continue
                raise ValueError(f"HLTST.fmu has no variable for {inst}.{var}")
            if name in out and out[name] != value:
                raise ValueError(f"{name}: {inst}.{var} = {value!r}, but {out[name]!r} for the other instance")
            out[name] = value
    return out


def run_system_fmu(fmu_path: Path, schedule: Schedule, read=TABLE_ANGLES) -> dict:
    """Run ``schedule`` through HLTST.fmu at ``fmu_path`` (FMI 2.0 or 3.0, with fmpy). Returns ``values``
    (name -> array of n_steps + 1: after initialisation, then after each step), ``time_s`` (same length) and
    ``step_wall_s`` / ``step_cpu_s`` (wall-clock / this thread's CPU seconds of the step loop: inputs, doStep
    and the reads)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu_path))
    fmi3 = str(md.fmiVersion).startswith("3")
    var = {v.name: v for v in md.modelVariables}
    params = _named_parameters(schedule, var)
    events = {}
    for k, items in schedule.events.items():
        out = []
        for inst, name, value in items:
            exposed = exposed_name(inst, name, var)
            if exposed is None or var[exposed].causality != "input":
                raise ValueError(f"HLTST.fmu has no input for {inst}.{name}")
            out.append((var[exposed].valueReference, value))
        events[k] = ([vr for vr, _ in out], [v for _, v in out])
    unzipped = tempfile.mkdtemp(prefix="twin-hltst-")
    messages: list[str] = []   # the FMU's log, kept (its runtime logs three lines at every instantiation)
    try:
        extract(str(fmu_path), unzipped)
        cls = FMU3Slave if fmi3 else FMU2Slave
        s = cls(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="HLTST")
        if fmi3:
            from fmpy.fmi3 import fmi3LogMessageCallback

            logger = fmi3LogMessageCallback(lambda env, status, category, message: messages.append(
                (message or b"").decode(errors="replace")))
            s.instantiate(logMessage=logger)
        else:
            from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, calloc, free
            from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE

            callbacks = fmi2CallbackFunctions()
            callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, category, message: messages.append(
                (message or b"").decode(errors="replace")))
            callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            s.instantiate(callbacks=callbacks)
        try:
            if fmi3:
                s.enterInitializationMode(startTime=0.0)
                set_real, set_int, get_real = s.setFloat64, s.setInt32, s.getFloat64
            else:
                s.setupExperiment(startTime=0.0)
                s.enterInitializationMode()
                set_real, set_int, get_real = s.setReal, s.setInteger, s.getReal
            for name, value in params.items():   # in Initialization Mode: after the container's start values
                v = var[name]
                if v.type in ("Real", "Float64"):
                    set_real([v.valueReference], [float(value)])
                else:
                    set_int([v.valueReference], [int(value)])
            s.exitInitializationMode()
            out_vrs = [var[n].valueReference for n in read]
            rows = np.empty((schedule.n_steps + 1, len(read)))
            rows[0] = get_real(out_vrs)
            h = schedule.step_s
            t0, c0 = time.perf_counter(), time.thread_time()
            for k in range(schedule.n_steps):
                ev = events.get(k)
                if ev is not None:
                    set_real(*ev)
                s.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
                rows[k + 1] = get_real(out_vrs)
            cpu, wall = time.thread_time() - c0, time.perf_counter() - t0
            s.terminate()
        except Exception as exc:   # fmpy's FMICallException: say what the FMU logged
            raise RuntimeError(f"HLTST.fmu: {exc}; its log: {' / '.join(messages[-5:])}") from None
        finally:
            s.freeInstance()
    finally:
        shutil.rmtree(unzipped, ignore_errors=True)
    return {"values": {n: rows[:, j] for j, n in enumerate(read)},
            "time_s": np.arange(schedule.n_steps + 1) * schedule.step_s, "step_wall_s": wall, "step_cpu_s": cpu}


def run_master(ssp: Path, schedule: Schedule, read=TABLE_ANGLES) -> dict:
    """The same ``schedule`` on our master (``HLTST.ssp`` at ``ssp``, the runner's order); same return as
    ``run_system_fmu``."""
    from ...cosim.master import Master
    from ...cosim.ssp import read_ssp
    from ..session.twin_system import ORDER

    m = Master(read_ssp(ssp), step_s=schedule.step_s, order=ORDER, parameters=schedule.parameters)
    try:
        m.initialize()
        idx = [m.index("table", n) for n in read]
        rows = np.empty((schedule.n_steps + 1, len(read)))
        rows[0] = m.values[idx]
        events = schedule.events
        t0, c0 = time.perf_counter(), time.thread_time()
        for k in range(schedule.n_steps):
            for inst, var, value in events.get(k, ()):
                m.set_input(inst, var, value)
            m.step()
            rows[k + 1] = m.values[idx]
        cpu, wall = time.thread_time() - c0, time.perf_counter() - t0
    finally:
        m.terminate()
    return {"values": {n: rows[:, j] for j, n in enumerate(read)},
            "time_s": np.arange(schedule.n_steps + 1) * schedule.step_s, "step_wall_s": wall, "step_cpu_s": cpu}
