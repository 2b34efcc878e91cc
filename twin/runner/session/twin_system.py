"""The HLTST system on our master: FMUs built on demand (``fmu_cache``), "first attitude, then position" moves,
settled reads.

A session is one co-simulation of HLTST.ssp with one controller mode and its parameters (FMU parameters are
fixed after initialisation, so a new mode is a new session). ``move`` sends a target pose to the compensator,
steps until every cylinder is slower than the settle velocity for the dwell time, and reads the pose:
measured angles averaged over the last ``read_window_s`` of the dwell, measured strokes (length at the
retracted stop + displacement-sensor reading, mean of the layer's two cylinders).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...core.control import Controller
from ...core.geometry import PAPER_TABLE, PlantParams, TableSpec
from ...cosim.master import Master, SettleDetector
from ...cosim.ssp import read_ssp
from ...fmu.ssp import CYLINDERS, parameter_bindings
from .fmu_cache import ensure_fmus  # noqa: F401  (runs build their FMUs on demand: fmu_cache.py)
from ...errors import RunError

ORDER = ["compensator", *CYLINDERS, "table"]


class FaultDetected(RunError, RuntimeError):
    """The twin detected a fault and stopped; the message says what and when."""


@dataclass
class SettledPose:
    """One settled move. Angles in rad, strokes in mm, times in s (session time)."""

    target_pitch_rad: float
    target_roll_rad: float
    pitch_rad: float
    roll_rad: float
    pitch_measured_rad: float
    roll_measured_rad: float
    stroke_pitch_mm: float
    stroke_roll_mm: float
    t_start_s: float
    t_settled_s: float
    settled: bool


class StopFlag:
    """Set from a signal handler; sessions check it between steps, so Ctrl-C never lands inside an FMU call."""

    def __init__(self):
        self.requested = False

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt


def session_parameters(plant: PlantParams, controller: Controller, table: TableSpec = PAPER_TABLE) -> dict:
    """instance -> {parameter: value} that a session sets at initialisation: the table's bindings (HLTST.ssp's for
    ``table``, without the payload input, set as an input), the plant's parameters, the controller's."""
    params = {inst: {k: v for k, v in values.items() if k != "payload_kg"}
              for inst, values in parameter_bindings(plant, table=table).items()}   # the table's own
    params["table"].update({k: v for k, v in asdict(plant).items()})
    params["compensator"].update(controller.fmu_parameters(plant))
    return params


class TwinSession:
    """One co-simulation of the HLTST system with one controller."""

    def __init__(self, ssp: Path, plant: PlantParams, controller: Controller, payload_kg: float, run: dict,
                 observers=(), time_offset_s: float = 0.0, stop: StopFlag | None = None, faults: list | None = None,
                 table: TableSpec = PAPER_TABLE):
        self.stop = stop or StopFlag()
        self.faults = faults if faults is not None else []   # pending Fault objects, sorted by time (shared)
        self.table = table
        params = session_parameters(plant, controller, table)
        self.master = Master(read_ssp(ssp), step_s=run["step_s"], order=ORDER, parameters=params,
                             start_time_s=0.0)
        self.master.time_offset_s = time_offset_s
        self.master.observers = list(observers)
        self.run = run
        self.controller = controller
        m = self.master
        m.initialize()
        m.set_input("table", "payload_kg", float(payload_kg))
        self.payload_kg = float(payload_kg)
        self._vel = [m.index(c, "velocity_mm_s") for c in CYLINDERS]
        self._meas = (m.index("table", "pitch_measured_rad"), m.index("table", "roll_measured_rad"))
        self._true = (m.index("table", "pitch_rad"), m.index("table", "roll_rad"))
        self._ext = {c: m.index(c, "extension_measured_mm") for c in CYLINDERS}
        self._lmin = {c: float(m.parameters[c]["length_min_mm"]) for c in CYLINDERS}
        self.dwell_steps = max(1, int(round(run["settle_dwell_s"] / m.step_s)))
        self.window_steps = max(1, min(self.dwell_steps, int(round(run["read_window_s"] / m.step_s))))
        self.max_steps = int(round(run["max_move_s"] / m.step_s))
        self._detector = SettleDetector(self._vel, run["settle_velocity_mm_s"], self.dwell_steps)
        self._buf = np.zeros((self.max_steps + 1, 2))
        self._len = [m.index(c, "length_mm") for c in CYLINDERS]
        self.divergence_mm = float(run.get("pair_divergence_mm", 1.0))
        self._last_settled = None
        ext = [self._ext[c] for c in CYLINDERS]
        # inclinometer watch per layer: (reading index, extension indices, last reading, stroke range since then)
        self._watch = [[self._meas[0], ext[0], ext[1], math.nan, 0.0, 0.0],
                       [self._meas[1], ext[2], ext[3], math.nan, 0.0, 0.0]]

    session_index = 0    # set by the run (RunContext.session)

    def record(self, kind: str, **fields) -> None:
        """Pass a /moves record (kind "session_start", "move" or "session_end") to the observers that take them,
        with the session, controller (mode and parameters, full precision) and payload filled in."""
        c = asdict(self.controller)
        mode = c.pop("mode")
        rec = {"kind": kind, "session": int(self.session_index), "controller": mode,
               "controller_parameter_names": list(c), "controller_parameter_values": [float(v) for v in c.values()],
               "payload_kg": self.payload_kg, **fields}
        for obs in self.master.observers:
            on_move = getattr(obs, "on_move", None)
            if on_move is not None:
                on_move(self.master, rec)

    def log_time_ns(self, step_index: int) -> int:
        """Log time [ns] of a step of this session (as the logger stamps it)."""
        m = self.master
        return int(round((m.time_offset_s + step_index * m.step_s) * 1e9))

    def measured_strokes_mm(self) -> tuple[float, float]:
        v = self.master.values
        s = {c: self._lmin[c] + v[self._ext[c]] for c in CYLINDERS}
        return 0.5 * (s["cyl_pitch_1"] + s["cyl_pitch_2"]), 0.5 * (s["cyl_roll_1"] + s["cyl_roll_2"])

    def move(self, pitch_rad: float, roll_rad: float, experiment: str = "", row: int = 0,
             layer: str = "") -> SettledPose:
        """Command a target pose and step until settled (or ``max_move_s``); ``experiment``, ``row`` and
        ``layer`` label its /moves record."""
        m = self.master
        k0 = m.step_index
        m.set_input("compensator", "target_pitch_rad", pitch_rad)
        m.set_input("compensator", "target_roll_rad", roll_rad)
        m.emit("info", f"move start: target pitch {math.degrees(pitch_rad):+.4f} deg, "
                       f"roll {math.degrees(roll_rad):+.4f} deg")
        t0 = m.time_s
        self._detector.reset()
        settled = False
        values = m.values
        i0, i1 = self._meas
        stop = self.stop
        for k in range(self.max_steps):
            if stop.requested:
                raise KeyboardInterrupt
            self.step_with_faults()
            self._buf[k, 0] = values[i0]
            self._buf[k, 1] = values[i1]
            self.check_pairs()
            self.watch_inclinometer()
            if self._detector.update(values):
                settled = True
                break
        n = k + 1
        w = min(n, self.window_steps)
        avg = self._buf[n - w:n].mean(axis=0)
        s4, s5 = self.measured_strokes_mm()
        pose = SettledPose(pitch_rad, roll_rad, float(values[self._true[0]]), float(values[self._true[1]]),
                           float(avg[0]), float(avg[1]), s4, s5, t0, m.time_s, settled)
        self.record("move", experiment=experiment, row=int(row), layer=layer, target_pitch_rad=float(pitch_rad),
                    target_roll_rad=float(roll_rad), move_start_ns=self.log_time_ns(k0),
                    window_start_ns=self.log_time_ns(m.step_index - w + 1), window_end_ns=self.log_time_ns(m.step_index),
                    pitch_measured_rad=pose.pitch_measured_rad, roll_measured_rad=pose.roll_measured_rad,
                    pitch_rad=pose.pitch_rad, roll_rad=pose.roll_rad, stroke_pitch_mm=s4, stroke_roll_mm=s5,
                    settle_time_s=m.time_s - t0, settled=settled)
        self._check_inclinometer(pose)
        if settled:
            m.emit("info", f"settled after {m.time_s - t0:.3f} s: pitch {math.degrees(pose.pitch_measured_rad):+.4f} "
                           f"deg, roll {math.degrees(pose.roll_measured_rad):+.4f} deg (measured)")
        else:
            m.emit("warning", f"not settled within {self.run['max_move_s']} s")
        return pose

    #: A layer whose measured stroke moved over a range of more than this [mm] while its inclinometer reading
    #: stayed exactly the same has a stuck inclinometer (1 mm ≈ 0.2°, above the largest allowed quantum 0.1°).
    STUCK_STROKE_MM = 1.0

    def watch_inclinometer(self) -> None:
        """Per step: a NaN reading is a dropout; a reading unchanged while the layer's stroke (mean of its two
        cylinders) moved over more than STUCK_STROKE_MM is stuck. Either emits an error and raises FaultDetected."""
        v = self.master.values
        for w in self._watch:
            reading = v[w[0]]
            if reading != reading:
                self._incl_fault("inclinometer reading lost (NaN)", "move stopped")
            s = 0.5 * (v[w[1]] + v[w[2]])
            if reading != w[3]:
                w[3], w[4], w[5] = reading, s, s
            else:
                if s < w[4]:
                    w[4] = s
                elif s > w[5]:
                    w[5] = s
                if w[5] - w[4] > self.STUCK_STROKE_MM:
                    self._incl_fault(f"inclinometer stuck (strokes moved {w[5] - w[4]:.2f} mm, readings unchanged)",
                                     "move stopped")

    def _incl_fault(self, what: str, action: str) -> None:
        m = self.master
        msg = f"fault: {what} at t={m.time_offset_s + m.time_s:.3f} s; {action}"
        m.emit("error", msg)
        raise FaultDetected(msg)

    def step_with_faults(self) -> None:
        """One master step, first injecting every fault whose time has come."""
        m = self.master
        faults = self.faults
        while faults and m.time_offset_s + m.time_s >= faults[0].time_s - 1e-12:
            f = faults.pop(0)
            m.set_input(f.instance, f.port, f.port_value)
            m.emit("warning", f"fault injected: {f.describe()} at t={m.time_offset_s + m.time_s:.3f} s")
        m.step()

    def check_pairs(self) -> None:
        """React (``_pair_fault``) when a layer's two cylinders differ by more than the limit."""
        v = self.master.values
        l1, l2, l3, l4 = self._len
        if abs(v[l1] - v[l2]) > self.divergence_mm or abs(v[l3] - v[l4]) > self.divergence_mm:
            self._pair_fault()

    def _pair_fault(self) -> None:
        """A layer's cylinders diverge: stop the move, hold the measured pose for 0.5 s, end the run."""
        m = self.master
        v = m.values
        d4 = v[self._len[0]] - v[self._len[1]]
        d5 = v[self._len[2]] - v[self._len[3]]
        layer, d = ("pitch", d4) if abs(d4) > self.divergence_mm else ("roll", d5)
        msg = (f"fault: the {layer} cylinders diverge by {d:+.3f} mm (limit {self.divergence_mm} mm) at "
               f"t={m.time_offset_s + m.time_s:.3f} s; move stopped, holding position")
        m.emit("error", msg)
        for axis, idx in (("pitch", self._meas[0]), ("roll", self._meas[1])):
            value = v[idx]
            if np.isfinite(value):
                m.set_input("compensator", f"target_{axis}_rad", float(value))
        for _ in range(int(round(0.5 / m.step_s))):
            self.step_with_faults()
        raise FaultDetected(msg)

    def _check_inclinometer(self, pose: "SettledPose") -> None:
        m = self.master
        if not (np.isfinite(pose.pitch_measured_rad) and np.isfinite(pose.roll_measured_rad)):
            msg = f"fault: inclinometer reading lost (NaN) at t={m.time_offset_s + m.time_s:.3f} s; move stopped"
            m.emit("error", msg)
            raise FaultDetected(msg)
        last = self._last_settled
        if last is not None:
            moved = max(abs(pose.stroke_pitch_mm - last.stroke_pitch_mm), abs(pose.stroke_roll_mm - last.stroke_roll_mm))
            still = max(abs(pose.pitch_measured_rad - last.pitch_measured_rad),
                        abs(pose.roll_measured_rad - last.roll_measured_rad))
            if moved > 1.0 and still < 1e-9:
                msg = (f"fault: inclinometer stuck (strokes moved {moved:.2f} mm, readings unchanged) at "
                       f"t={m.time_offset_s + m.time_s:.3f} s")
                m.emit("error", msg)
                raise FaultDetected(msg)
        self._last_settled = pose

    def close(self, status: str = "ok") -> None:
        self.master.terminate(status)
