"""The HLTST system on our master: FMUs built on demand, "first attitude, then position" moves, settled reads.

A session is one co-simulation of HLTST.ssp with one controller mode and its parameters (FMU parameters are
fixed after initialisation, so a new mode is a new session). ``move`` sends a target pose to the compensator,
steps until every cylinder is slower than the settle velocity for the dwell time, and reads the pose:
measured angles averaged over the last ``read_window_s`` of the dwell, measured strokes (length at the
retracted stop + displacement-sensor reading, mean of the layer's two cylinders).
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...core.geometry import PAPER_TABLE, PlantParams, TableSpec
from ...core.kinematics import (check_stroke_range, compensated_inverse_mm, inverse_mm, linear_fit, linear_inverse_mm,
                               load_aware_inverse_mm)
from ...cosim.master import Master, SettleDetector
from ...cosim.ssp import read_ssp
from ...fmu.build import CORE, CORE_MODULES, FMU_SRC, PACKAGE, build_into, build_lock
from ...fmu.native import NATIVE_SOURCES, python_record
from ...fmu.ssp import CYLINDERS, parameter_bindings
from ...log.atomic import write_atomic
from .faults import FaultDetected
from .scenario import CONTROLLERS

ORDER = ["compensator", *CYLINDERS, "table"]
#: Where runs build their FMUs on demand: ``build/fmu`` (FMI 3.0: ``build/fmu3``) under the current folder
#: (as ``twin fmu build``).
DEFAULT_BUILD_DIR = Path("build") / "fmu"
DEFAULT_BUILD_DIR3 = Path("build") / "fmu3"


def _source_hash() -> str:
    """What a build depends on: its sources and the interpreter it records (``python_record``), so a build made
    by another Python (the system's, a venv's) is rebuilt rather than reused with the other's record."""
    h = hashlib.sha256()
    for f in sorted(FMU_SRC.glob("*.py")) + [CORE / m for m in CORE_MODULES] + \
            sorted((PACKAGE / "fmu").glob("*.py")) + list(NATIVE_SOURCES):
        h.update(f.name.encode() + f.read_bytes())
    h.update(b"python\0" + python_record())
    return h.hexdigest()


def ensure_fmus(build_dir: Path | None = None, fmi: int = 2) -> dict[str, Path]:
    """Build the FMUs and HLTST.ssp unless ``build_dir`` already holds a build of the current sources.

    Under the folder's build lock: of two processes starting on a fresh checkout, one builds (atomically) and
    the other waits, then finds the stamp of the same sources and reuses that build. ``fmi``: the FMUs' FMI
    version, 2 (default folder build/fmu) or 3 (build/fmu3).
    """
    if fmi not in (2, 3):
        raise ValueError(f"FMI version must be 2 or 3, got {fmi!r}")
    # the default is relative: the current folder at the call
    build_dir = Path(build_dir if build_dir is not None else DEFAULT_BUILD_DIR3 if fmi == 3 else DEFAULT_BUILD_DIR)
    build_dir = build_dir.resolve()
    stamp = build_dir / ".source-hash"
    want = _source_hash() + ("\nfmi 3" if fmi == 3 else "")
    names = ("SwingTable", "Compensator", "HydraulicCylinder", "HLTST")
    paths = {n: build_dir / (f"{n}.ssp" if n == "HLTST" else f"{n}.fmu") for n in names}

    def current() -> bool:  # the stamp is written last, after every file is in place
        return stamp.exists() and stamp.read_text(encoding="utf-8") == want and all(p.exists() for p in paths.values())

    if current():  # no lock needed (and none taken: a read-only checkout with a build works)
        return paths
    with build_lock(build_dir):
        if current():  # another process built the same sources while this one waited
            return paths
        paths = build_into(build_dir, None, fmi=fmi)
        write_atomic(stamp, want)
    return paths


@dataclass
class Controller:
    """A controller mode with its identified parameters."""

    mode: str = "linear"
    delta_r4_mm: float = 0.0
    delta_r5_mm: float = 0.0
    offset_stroke4_mm: float = 0.0
    offset_stroke5_mm: float = 0.0
    mean_delta4_mm: float = 0.0
    mean_delta5_mm: float = 0.0
    compliance_mm_per_kg: float = 0.0

    @classmethod
    def from_section(cls, mode: str, section: dict) -> "Controller":
        """From a scenario's [controller] section (its mode replaced by ``mode``)."""
        return cls(mode, **{k: float(v) for k, v in section.items() if k != "mode"})

    def commands_mm(self, pitch_rad, roll_rad, plant: PlantParams, payload_kg: float = 0.0,
                    table: TableSpec = PAPER_TABLE) -> tuple:
        """Core model of the Compensator FMU's command for a target on ``table`` with the plant ``plant`` (whose
        groove spacings the controller uses), to check targets before running."""
        p, r = table.pitch, table.roll
        L4, L5 = plant.L4_mm, plant.L5_mm
        if self.mode == "load_aware":
            return load_aware_inverse_mm(pitch_rad, roll_rad, self.delta_r4_mm, self.delta_r5_mm, self.mean_delta4_mm,
                                         self.mean_delta5_mm, self.compliance_mm_per_kg * payload_kg, L4, L5,
                                         p, r, check=False)
        if self.mode == "linear":
            return (linear_inverse_mm(pitch_rad, linear_fit(p), p, check=False),
                    linear_inverse_mm(roll_rad, linear_fit(r), r, check=False))
        if self.mode == "nominal":
            return inverse_mm(pitch_rad, p, check=False), inverse_mm(roll_rad, r, check=False)
        s4, s5 = compensated_inverse_mm(pitch_rad, roll_rad, self.delta_r4_mm, self.delta_r5_mm, L4, L5, p, r,
                                        check=False)
        if self.mode == "extended":
            s4, s5 = s4 + self.offset_stroke4_mm, s5 + self.offset_stroke5_mm
        return s4, s5

    def check_targets(self, targets_rad, plant: PlantParams, table: TableSpec = PAPER_TABLE) -> None:
        """Refuse (ValueError) any target beyond the table's working range or whose command on ``plant`` leaves
        the stroke range between the table's end stops (load_aware: at no load and at the rated payload)."""
        t = np.asarray(targets_rad, dtype=float).reshape(-1, 2)
        bad = np.abs(t) > table.angle_limit_rad + 1e-12
        if np.any(bad):
            i = int(np.flatnonzero(bad.any(axis=1))[0])
            raise ValueError(f"target {np.degrees(t[i]).round(4).tolist()} deg is beyond ±{table.angle_limit_deg:g} deg")
        payloads = (0.0, float(table.rated_payload_kg)) if self.mode == "load_aware" else (0.0,)
        for payload in payloads:
            self._check_commands(t, *self.commands_mm(t[:, 0], t[:, 1], plant, payload, table), table)

    def _check_commands(self, t, s4, s5, table: TableSpec = PAPER_TABLE) -> None:
        for s, layer in ((s4, "pitch"), (s5, "roll")):
            try:
                check_stroke_range(s, table.layers[layer], f"{self.mode} command")
            except ValueError as exc:
                g = table.layers[layer]
                s_arr = np.asarray(s, dtype=float)
                i = int(np.argmax(np.maximum(g.s_min_mm - s_arr, s_arr - g.s_max_mm)))
                raise ValueError(f"target {np.degrees(t[i]).round(4).tolist()} deg: {exc}") from None

    def fmu_parameters(self, plant: PlantParams) -> dict:
        """Compensator FMU parameters for driving ``plant``: the groove spacings are design dimensions, so the
        controller uses the ones the table is built with."""
        d = asdict(self)
        d["mode"] = CONTROLLERS[self.mode]
        d["L4_mm"], d["L5_mm"] = plant.L4_mm, plant.L5_mm
        return d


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


class TwinSession:
    """One co-simulation of the HLTST system with one controller."""

    def __init__(self, ssp: Path, plant: PlantParams, controller: Controller, payload_kg: float, run: dict,
                 observers=(), time_offset_s: float = 0.0, stop: StopFlag | None = None, faults: list | None = None,
                 table: TableSpec = PAPER_TABLE):
        self.stop = stop or StopFlag()
        self.faults = faults if faults is not None else []   # pending Fault objects, sorted by time (shared)
        self.table = table
        params = {inst: {k: v for k, v in values.items() if k != "payload_kg"}
                  for inst, values in parameter_bindings(plant, table=table).items()}   # the table's own
        params["table"].update({k: v for k, v in asdict(plant).items()})
        params["compensator"].update(controller.fmu_parameters(plant))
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

    def _ns(self, step_index: int) -> int:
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
                    target_roll_rad=float(roll_rad), move_start_ns=self._ns(k0),
                    window_start_ns=self._ns(m.step_index - w + 1), window_end_ns=self._ns(m.step_index),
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
