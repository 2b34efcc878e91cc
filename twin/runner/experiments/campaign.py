"""Experiments on the twin: identification, uniform-design validation, trajectory, campaign.

All experiments run on ``TwinSession`` (our master on HLTST.ssp). Sessions of one run share one time line
(each starts where the previous ended) so that one log holds the whole run.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ...core.control import Controller
from ...core.design import uniform_design
from ...core.geometry import PAPER_TABLE, TableSpec
from ...core.identify import IdentificationData, fit
from ...cosim.master import FMI_STATUS, FMIError
from ..inputs.scenario import Scenario
from ..session.twin_system import SettledPose, StopFlag, TwinSession


def identification_targets_deg(layers, step_deg: float, max_deg: float) -> list[tuple[str, float, float]]:
    """Paper Tables 3/4 protocol per layer: 0 → +step … +max → 0 → −step … −max → 0 (other axis at 0)."""
    n = int(math.floor(max_deg / step_deg + 1e-9))
    up = [k * step_deg for k in range(0, n + 1)]
    seq = up + up[-2::-1] + [-a for a in up[1:]] + [-a for a in up[-2::-1]]
    out = []
    for layer in layers:
        for a in seq:
            out.append((layer, a, 0.0) if layer == "pitch" else (layer, 0.0, a))
    return out


def design_targets_deg(runs: int, table: TableSpec = PAPER_TABLE) -> tuple[np.ndarray, object]:
    """Targets (pitch, roll) [deg] of the uniform design U_runs(runs²) over the table's working range."""
    d = uniform_design(runs, 2)
    lim = table.angle_limit_deg
    return d.scaled(-lim, lim), d


@dataclass
class RunContext:
    """What a run needs besides the scenario: the SSP, observers, a progress callback."""

    ssp: object
    observers: list = field(default_factory=list)
    progress: object = None          # callable(n=1) or None
    time_s: float = 0.0              # end of the last session on the run's time line
    stop: StopFlag = field(default_factory=StopFlag)
    faults: list = field(default_factory=list)     # pending faults of the run, sorted by time
    #: results so far, by file stem ("identification", "identification_rated_load", "validation", "trajectory"):
    #: rows appended as each move ends, so a fault or a stop still writes them (``twin.runner.experiments.run``)
    partial: dict = field(default_factory=dict)
    phase: str = "simulation"        # "simulation", then "analysis" (a stop signal then interrupts at once)
    sessions: int = 0                # sessions started so far

    def session(self, scenario: Scenario, controller: Controller, payload_kg: float,
                experiment: str = "") -> TwinSession:
        self.stop.check()
        s = TwinSession(self.ssp, scenario.plant_params(), controller, payload_kg, scenario.run, self.observers,
                        table=scenario.table,
                        time_offset_s=self.time_s, stop=self.stop, faults=self.faults)
        s.session_index = self.sessions
        self.sessions += 1
        s.record("session_start", experiment=experiment)
        s.master.emit("info", f"mode change: session with controller {controller.mode} "
                              f"(Δr4 {controller.delta_r4_mm:+.5f} mm, Δr5 {controller.delta_r5_mm:+.5f} mm), "
                              f"payload {payload_kg:g} kg")
        return s

    def close(self, session: TwinSession, status: str = "ok") -> None:
        session.record("session_end", status=status)
        self.time_s += session.master.time_s
        session.close(status)

    def tick(self) -> None:
        if self.progress is not None:
            self.progress(1)


def _closing(ctx: RunContext, session: TwinSession, fn):
    try:
        out = fn()
    except FMIError as exc:
        session.master.emit("error", f"fault: FMU error: {exc} (instance {exc.instance}, t={exc.time_s:.6f} s, "
                                     f"{FMI_STATUS.get(exc.status, exc.status)}); terminating all instances")
        ctx.close(session, "error")
        raise
    except BaseException:
        ctx.close(session, "error")
        raise
    ctx.close(session, "ok")
    return out


def identification_rows_data(rows: list[dict]) -> IdentificationData:
    """IdentificationData from the rows that ``run_identification`` collects in ``RunContext.partial``."""
    return IdentificationData(*(np.array([r[k] for r in rows]) for k in
                                ("layer", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad",
                                 "actual_roll_rad", "stroke_mm", "payload_kg")))


def run_identification(scenario: Scenario, ctx: RunContext, controller: Controller | None = None,
                       payload_kg: float | None = None, part: str = "identification"
                       ) -> tuple[IdentificationData, list[SettledPose]]:
    """The identification experiment: one settled pose per protocol step; rows in the identification CSV format (docs/model.md)
    (also collected in ``ctx.partial[part]`` as they come)."""
    exp = scenario.experiment
    targets = identification_targets_deg(exp["layers"], exp["step_deg"], exp["max_deg"])
    controller = controller or Controller("linear")
    controller.check_targets([(math.radians(p), math.radians(r)) for _, p, r in targets], scenario.plant_params(), scenario.table)
    payload = scenario.load["payload_kg"] if payload_kg is None else payload_kg
    session = ctx.session(scenario, controller, payload, "identification")

    done = ctx.partial.setdefault(part, [])

    def go():
        poses = []
        for i, (layer, p, r) in enumerate(targets):
            session.master.emit("info", f"identification row: layer {layer}")
            pose = session.move(math.radians(p), math.radians(r), "identification", i, layer)
            poses.append(pose)
            done.append({"layer": layer, "target_pitch_rad": pose.target_pitch_rad,
                         "target_roll_rad": pose.target_roll_rad, "actual_pitch_rad": pose.pitch_measured_rad,
                         "actual_roll_rad": pose.roll_measured_rad, "payload_kg": float(payload),
                         "stroke_mm": pose.stroke_pitch_mm if layer == "pitch" else pose.stroke_roll_mm})
            ctx.tick()
        return poses

    poses = _closing(ctx, session, go)
    layer = np.array([t[0] for t in targets])
    data = IdentificationData(
        layer, np.array([p.target_pitch_rad for p in poses]), np.array([p.target_roll_rad for p in poses]),
        np.array([p.pitch_measured_rad for p in poses]), np.array([p.roll_measured_rad for p in poses]),
        np.array([p.stroke_pitch_mm if lay == "pitch" else p.stroke_roll_mm for lay, p in zip(layer, poses)]),
        np.full(len(poses), float(payload)))
    return data, poses


def run_uniform(scenario: Scenario, ctx: RunContext, controllers: dict[str, Controller], payloads_kg,
                runs: int) -> tuple[list[dict], object]:
    """Uniform-design validation: each target from U_runs(runs²), back to 0 between moves, per payload and
    controller. Returns one row per move and the design."""
    points_deg, design = design_targets_deg(runs, scenario.table)
    targets_rad = np.radians(points_deg)
    for c in controllers.values():
        c.check_targets(targets_rad, scenario.plant_params(), scenario.table)
    rows = []
    done = ctx.partial.setdefault("validation", [])
    for payload in payloads_kg:
        for name, controller in controllers.items():
            session = ctx.session(scenario, controller, payload, "uniform_design")

            def go():
                out = []
                for i, (p, r) in enumerate(targets_rad, start=1):
                    pose = session.move(float(p), float(r), "uniform_design", i)
                    out.append({"payload_kg": float(payload), "controller": name, "run": i, **asdict(pose)})
                    done.append(out[-1])
                    session.move(0.0, 0.0, "return_to_level", i)
                    ctx.tick()
                return out

            rows += _closing(ctx, session, go)
    return rows, design


def run_trajectory(scenario: Scenario, ctx: RunContext) -> list[dict]:
    """A time table of targets: at each time the target jumps to the next point; the run ends after the last
    point has been held for ``hold_s`` (or settled)."""
    controller = Controller.from_section(scenario.controller["mode"], scenario.controller)
    points = scenario.experiment["points"]
    controller.check_targets([(math.radians(p), math.radians(r)) for _, p, r in points], scenario.plant_params(), scenario.table)
    session = ctx.session(scenario, controller, scenario.load["payload_kg"], "trajectory")
    m = session.master

    done = ctx.partial.setdefault("trajectory", [])

    def go():
        out = []
        for i, (t, p, r) in enumerate(points):
            while m.time_s < t - 1e-12:
                ctx.stop.check()
                session.step_with_faults()
                session.check_pairs()
                session.watch_inclinometer()
            m.set_input("compensator", "target_pitch_rad", math.radians(p))
            m.set_input("compensator", "target_roll_rad", math.radians(r))
            m.emit("info", f"move start: target pitch {p:+.4f} deg, roll {r:+.4f} deg")
            k0, t0 = m.step_index, m.time_s
            end = points[i + 1][0] if i + 1 < len(points) else t + max(scenario.run["hold_s"], 0.5)
            while m.time_s < end - 1e-12:
                ctx.stop.check()
                session.step_with_faults()
                session.check_pairs()
                session.watch_inclinometer()
            s4, s5 = session.measured_strokes_mm()
            session.record("move", experiment="trajectory", row=i, target_pitch_rad=math.radians(p),
                           target_roll_rad=math.radians(r), move_start_ns=session.log_time_ns(k0),
                           window_start_ns=session.log_time_ns(m.step_index), window_end_ns=session.log_time_ns(m.step_index),
                           pitch_measured_rad=m.get("table", "pitch_measured_rad"),
                           roll_measured_rad=m.get("table", "roll_measured_rad"), pitch_rad=m.get("table", "pitch_rad"),
                           roll_rad=m.get("table", "roll_rad"), stroke_pitch_mm=s4, stroke_roll_mm=s5,
                           settle_time_s=m.time_s - t0, settled=False)
            out.append({"time_s": m.time_s, "target_pitch_deg": p, "target_roll_deg": r,
                        "pitch_deg": math.degrees(m.get("table", "pitch_rad")),
                        "roll_deg": math.degrees(m.get("table", "roll_rad")),
                        "pitch_measured_deg": math.degrees(m.get("table", "pitch_measured_rad")),
                        "roll_measured_deg": math.degrees(m.get("table", "roll_measured_rad"))})
            done.append(out[-1])
            ctx.tick()
        return out

    return _closing(ctx, session, go)


def controller_from_fit(name: str, plain, extended=None, load=None) -> Controller:
    if name == "load_aware":
        b = load.beta
        return Controller("load_aware", float(b[0]), float(b[1]), mean_delta4_mm=float(b[2]),
                          mean_delta5_mm=float(b[3]), compliance_mm_per_kg=float(b[4]))
    if name == "linear":
        return Controller("linear")
    if name == "nominal":
        return Controller("nominal")
    if name == "compensated":
        return Controller("compensated", float(plain.beta[0]), float(plain.beta[1]))
    if name == "extended":
        e = extended
        return Controller("extended", float(e.beta[0]), float(e.beta[1]), float(e.beta[2]), float(e.beta[3]))
    raise ValueError(f"unknown controller {name!r}")


def run_campaign(scenario: Scenario, ctx: RunContext) -> dict:
    """Identification on the twin → LM fit → uniform-design validation at every payload and controller.

    The Δr used by the compensated controller come from the mean-radius model (unbiased for any plant truth;
    ``twin.core.identify``); the paper's plain M7 fit is reported next to it.
    """
    exp = scenario.experiment
    geoms = {"pitch": scenario.table.pitch, "roll": scenario.table.roll}
    data, id_poses = run_identification(scenario, ctx, Controller("linear"), payload_kg=0.0)
    paper = fit(data, scenario.plant["L4_mm"], scenario.plant["L5_mm"], model="plain", **geoms)
    plain = fit(data, scenario.plant["L4_mm"], scenario.plant["L5_mm"], model="radius", **geoms)
    extended = None
    if "extended" in exp["controllers"]:
        extended = fit(data, scenario.plant["L4_mm"], scenario.plant["L5_mm"], model="extended", **geoms)
    load_fit, data_loaded = None, None
    if "load_aware" in exp["controllers"]:
        rated = max(exp["payloads_kg"])
        if rated <= 0:
            raise ValueError("the load_aware controller needs a payload > 0 in experiment.payloads_kg")
        data_loaded, _ = run_identification(scenario, ctx, Controller("linear"), payload_kg=rated,
                                            part="identification_rated_load")
        both = _concat(data, data_loaded)
        load_fit = fit(both, scenario.plant["L4_mm"], scenario.plant["L5_mm"], model="load", **geoms)
    controllers = {name: controller_from_fit(name, plain, extended, load_fit) for name in exp["controllers"]}
    rows, design = run_uniform(scenario, ctx, controllers, exp["payloads_kg"], exp["runs"])
    return {"identification_data": data, "identification_poses": id_poses, "fit": plain, "fit_paper": paper,
            "fit_extended": extended, "fit_load": load_fit, "identification_data_loaded": data_loaded,
            "controllers": controllers, "rows": rows, "design": design}


def _concat(a: IdentificationData, b: IdentificationData) -> IdentificationData:
    return IdentificationData(*(np.concatenate([getattr(a, k), getattr(b, k)]) for k in
                                ("layer", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad",
                                 "actual_roll_rad", "stroke_mm", "payload_kg")))


def progress_total(scenario: Scenario) -> int:
    """How many progress ticks a scenario makes (moves or points)."""
    e = scenario.experiment
    n_id = len(identification_targets_deg(e.get("layers", ["pitch"]), e.get("step_deg", 1.0), e.get("max_deg", 5.0))) \
        if scenario.kind in ("identification", "campaign") else 0
    if scenario.kind == "campaign" and "load_aware" in e.get("controllers", []):
        n_id *= 2
    n_val = e.get("runs", 0) * len(e.get("payloads_kg", [])) * len(e.get("controllers", [])) \
        if scenario.kind in ("uniform_design", "campaign") else 0
    n_traj = len(e.get("points", [])) if scenario.kind == "trajectory" else 0
    return n_id + n_val + n_traj


def preflight(scenario: Scenario) -> None:
    """Check every target of a scenario against ±5° and the stroke limits of each controller known before the
    run (ValueError). Compensated controllers of a campaign are checked after identification, before validation."""
    kind, e, c = scenario.kind, scenario.experiment, scenario.controller
    given = Controller.from_section(c["mode"], c)
    plant, table = scenario.plant_params(), scenario.table
    if kind in ("identification", "campaign"):
        t = [(math.radians(p), math.radians(r)) for _, p, r in
             identification_targets_deg(e["layers"], e["step_deg"], e["max_deg"])]
        (given if kind == "identification" else Controller("linear")).check_targets(t, plant, table)
    if kind in ("uniform_design", "campaign"):
        pts = np.radians(design_targets_deg(e["runs"], table)[0])
        for name in e["controllers"]:
            if kind == "uniform_design":
                Controller.from_section(name, c).check_targets(pts, plant, table)
            elif name in ("linear", "nominal"):
                Controller(name).check_targets(pts, plant, table)
    if kind == "trajectory":
        given.check_targets([(math.radians(p), math.radians(r)) for _, p, r in e["points"]], plant, table)
