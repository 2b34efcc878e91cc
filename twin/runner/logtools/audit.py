"""``twin audit LOG.mcap``: rebuild a run's results from the raw /fmu/* signals and the documented rules, and
compare them with the report attached to the log.

Nothing is taken from ``/moves`` or from the report itself. What the audit uses:
- the scenario as recorded in the ``parameters`` metadata (JSON values): kind, experiment, run rules, plant L4/L5;
- /params: session starts (one record set per session) and each session's parameters (controller mode and its
  identified values, cylinders' ``length_min_mm``);
- /fmu/*: the compensator's target inputs, the cylinders' velocities and sensor readings, the table's
  measured and true angles and payload.
Rules (also in the log's ``run`` metadata, ``rule.*``): inside a session moves follow each other without a
gap, each starting at the step after the previous settle step; a move settles at the first step at which
every cylinder's |velocity_mm_s| has been below ``run.settle_velocity_mm_s`` for ``dwell =
max(1, round(settle_dwell_s / step_s))`` steps of the move (or ends unsettled after ``round(max_move_s /
step_s)`` steps); the reading is the mean of the last ``max(1, min(dwell, round(read_window_s / step_s)))``
steps of the move; strokes are ``length_min_mm + extension_measured_mm``, the mean of a layer's two cylinders.
Sessions: identification (protocol targets, linear controller), the rated-load identification when load_aware
is validated, then validation sessions (payload × controller) whose odd moves are the design runs.

The identification fits use ``twin.core.identify.fit`` and the tables the metric functions of
``twin.runner.experiments.campaign``; every number is compared with the attached report: a mismatch is
|a − b| > ``REL_TOL`` · max(|a|, |b|) + ``ABS_TOL``, or differing text, booleans, None or list lengths.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...core.control import CONTROLLERS, Controller
from ...core.design import uniform_design
from ...core.identify import IdentificationData, compensated_model_text, fit
from ...log.reader import chunk_data_for, read_log
from ...fmu.ssp import CYLINDERS
from ...log.verify import verify
from ...log.safetext import json_default
from ..experiments.campaign import controller_from_fit, design_targets_deg, identification_targets_deg
from ..outputs.metrics import fit_summary, reductions, validation_metrics
from ...errors import InputError

REL_TOL = 1e-9
ABS_TOL = 1e-15
MODE_NAME = {v: k for k, v in CONTROLLERS.items()}


class AuditError(InputError, ValueError):
    """The log cannot be audited (not a finished hltst-twin run log, no report, inconsistent moves)."""



def log_table(scenario: dict):
    """The ``TableSpec`` a run used, from its ``parameters`` metadata (``scenario["table"]``; older logs: the
    paper's table)."""
    from ..inputs.table_file import table_from_parameters

    return table_from_parameters({f"table.{k}": json.dumps(v) for k, v in (scenario.get("table") or {}).items()})

def _unflatten(params: dict) -> dict:
    """The ``parameters`` metadata (dotted keys, JSON values) back into the scenario's nested tables."""
    out: dict = {}
    for key, text in params.items():
        try:
            value = json.loads(text)
        except ValueError:
            raise AuditError(f"parameters metadata: {key} = {text!r} is not JSON") from None
        *path, name = key.split(".")
        node = out
        for part in path:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise AuditError(f"parameters metadata: {key} is both a value and a table")
        node[name] = value
    return out


# -- moves from the raw signals -------------------------------------------------------------------------------
def _sessions(log) -> list[dict]:
    """Session start times and parameters from /params (one record per instance and session)."""
    params = log.topic("/params")
    if not params:
        raise AuditError("no /params channel")
    sessions: list[dict] = []
    for t, msg in zip(params[0].times_ns, params[0].messages):
        if not sessions or sessions[-1]["t_ns"] != t:
            sessions.append({"t_ns": int(t), "params": {}})
        sessions[-1]["params"][msg.instance] = dict(zip(msg.names, msg.values))
    return sessions


def segment_moves(log, run: dict, moves: bool = True) -> list[dict]:
    """Every session (steps, parameters, payload) and, with ``moves``, every move of it rebuilt with the settle
    and reading-window rules."""
    table, comp = log.fmu("table"), log.fmu("compensator")
    cyl = {c: log.fmu(c) for c in CYLINDERS}
    if table is None or comp is None or any(v is None for v in cyl.values()):
        raise AuditError("not a hltst-twin log (needs /fmu/table, /fmu/compensator and the four cylinders)")
    t = np.asarray(table.times_ns, dtype=np.int64)
    for ch in (comp, *cyl.values()):
        if not np.array_equal(np.asarray(ch.times_ns, dtype=np.int64), t):
            raise AuditError(f"{ch.topic} is not sampled at the table's steps")
    step_s = float(run["step_s"])
    dwell = max(1, int(round(run["settle_dwell_s"] / step_s)))
    window = max(1, min(dwell, int(round(run["read_window_s"] / step_s))))
    max_steps = int(round(run["max_move_s"] / step_s))
    speed = np.max(np.abs(np.column_stack([cyl[c].columns["velocity_mm_s"] for c in CYLINDERS])), axis=1)
    slow = speed < float(run["settle_velocity_mm_s"])
    # run length of slow steps ending at each step; a move starting at k has counted min(run, j − k + 1) at j,
    # so it settles at the first j >= k + dwell − 1 whose run is >= dwell
    idx = np.arange(len(slow))
    runs = idx - np.maximum.accumulate(np.where(slow, -1, idx))
    settle_candidates = np.flatnonzero(runs >= dwell)
    tp, tr = comp.columns["target_pitch_rad"], comp.columns["target_roll_rad"]
    mp, mr = table.columns["pitch_measured_rad"], table.columns["roll_measured_rad"]
    sessions = _sessions(log)
    out = []
    for si, s in enumerate(sessions):
        first = int(np.searchsorted(t, s["t_ns"], side="right"))
        last = int(np.searchsorted(t, sessions[si + 1]["t_ns"], side="right")) - 1 if si + 1 < len(sessions) \
            else len(t) - 1
        lmin = {c: float(s["params"][c]["length_min_mm"]) for c in CYLINDERS}
        mode = MODE_NAME.get(int(s["params"]["compensator"]["mode"]), "?")
        found, k = [], first
        while moves and k <= last:
            end, settled = None, False
            c = int(np.searchsorted(settle_candidates, k + dwell - 1))
            if c < len(settle_candidates) and settle_candidates[c] <= min(k + max_steps - 1, last):
                end, settled = int(settle_candidates[c]), True
            if end is None:
                end = k + max_steps - 1
                if end > last:   # the session (run) ended inside this move: not a finished move
                    break
            if np.any(tp[k:end + 1] != tp[k]) or np.any(tr[k:end + 1] != tr[k]):
                raise AuditError(f"session {si}: the target changes inside the move starting at "
                                 f"{t[k] / 1e9:.3f} s (the settle rule does not segment this log)")
            n = end - k + 1
            w = min(n, window)
            buf = np.column_stack([mp[end - w + 1:end + 1], mr[end - w + 1:end + 1]])
            avg = buf.mean(axis=0)
            st = {c: lmin[c] + cyl[c].columns["extension_measured_mm"][end] for c in CYLINDERS}
            found.append({
                "target_pitch_rad": float(tp[k]), "target_roll_rad": float(tr[k]),
                "pitch_rad": float(table.columns["pitch_rad"][end]), "roll_rad": float(table.columns["roll_rad"][end]),
                "pitch_measured_rad": float(avg[0]), "roll_measured_rad": float(avg[1]),
                "stroke_pitch_mm": float(0.5 * (st["cyl_pitch_1"] + st["cyl_pitch_2"])),
                "stroke_roll_mm": float(0.5 * (st["cyl_roll_1"] + st["cyl_roll_2"])),
                "settled": settled, "start_step": k, "end_step": end,
                "payload_kg": float(table.columns["payload_kg"][end]),
            })
            k = end + 1
        out.append({"moves": found, "mode": mode, "params": s["params"], "first": first, "last": last,
                    "t_ns": s["t_ns"], "payload_kg": float(table.columns["payload_kg"][first])
                    if first <= last else float("nan")})
    return out


def _identification(session: dict, exp: dict, label: str, checks: dict) -> IdentificationData:
    targets = identification_targets_deg(exp["layers"], exp["step_deg"], exp["max_deg"])
    moves = session["moves"]
    if len(moves) != len(targets):
        raise AuditError(f"{label}: {len(moves)} moves in the log, the protocol has {len(targets)}")
    diff = max(max(abs(m["target_pitch_rad"] - math.radians(p)), abs(m["target_roll_rad"] - math.radians(r)))
               for m, (_, p, r) in zip(moves, targets))
    checks.setdefault("targets", []).append(diff)
    layer = np.array([lay for lay, _, _ in targets])
    return IdentificationData(
        layer, np.array([m["target_pitch_rad"] for m in moves]), np.array([m["target_roll_rad"] for m in moves]),
        np.array([m["pitch_measured_rad"] for m in moves]), np.array([m["roll_measured_rad"] for m in moves]),
        np.array([m["stroke_pitch_mm"] if lay == "pitch" else m["stroke_roll_mm"] for lay, m in zip(layer, moves)]),
        np.full(len(moves), session["payload_kg"]))


def _validation_rows(sessions: list[dict], exp: dict, checks: dict) -> list[dict]:
    points = np.radians(design_targets_deg(exp["runs"])[0])
    rows = []
    names = list(exp["controllers"])
    want = [(float(p), c) for p in exp["payloads_kg"] for c in names]
    if len(sessions) != len(want):
        raise AuditError(f"{len(sessions)} validation sessions in the log, the scenario has {len(want)}")
    for s, (payload, name) in zip(sessions, want):
        moves = s["moves"]
        if len(moves) != 2 * len(points):
            raise AuditError(f"validation session {name} {payload:g} kg: {len(moves)} moves, expected "
                             f"{2 * len(points)} (design runs and returns to level)")
        checks.setdefault("targets", []).append(max(
            max(abs(m["target_pitch_rad"] - p), abs(m["target_roll_rad"] - r))
            for m, (p, r) in zip(moves[0::2], points)))
        checks["targets"].append(max(max(abs(m["target_pitch_rad"]), abs(m["target_roll_rad"])) for m in moves[1::2]))
        checks.setdefault("payload", []).append(abs(s["payload_kg"] - payload))
        for i, m in enumerate(moves[0::2], start=1):
            rows.append({"payload_kg": s["payload_kg"], "controller": name, "run": i,
                         **{k: m[k] for k in ("target_pitch_rad", "target_roll_rad", "pitch_rad", "roll_rad",
                                              "pitch_measured_rad", "roll_measured_rad")}})
    return rows


def _controller_params(sessions, names, plain, extended, load_fit) -> list[dict]:
    """The controller parameters each validation session ran with (/params) next to those the fit gives."""
    out = []
    for s, name in zip(sessions, names):
        c = asdict(controller_from_fit(name, plain, extended, load_fit))
        c.pop("mode")
        logged = s["params"]["compensator"]
        out.append({"controller": name, "from_fit": c, "logged": {k: float(logged[k]) for k in c}})
    return out


def recompute(log, scenario: dict) -> tuple[dict, dict]:
    """Tables rebuilt from the raw signals (keys as in report.json) and consistency checks (max deviations)."""
    kind, exp, run = scenario["kind"], scenario["experiment"], scenario["run"]
    L4, L5 = float(scenario["plant"]["L4_mm"]), float(scenario["plant"]["L5_mm"])
    table = log_table(scenario)
    geoms = {"pitch": table.pitch, "roll": table.roll}   # the log's own table (older logs: the paper's)
    sessions = segment_moves(log, run, moves=kind != "trajectory")
    checks: dict = {}
    tables: dict = {}
    if kind == "identification":
        data = _identification(sessions[0], exp, "identification", checks)
        tables["identified"] = fit_summary(fit(data, L4, L5, model="radius", **geoms))
        tables["identified_paper_model"] = fit_summary(fit(data, L4, L5, model="plain", **geoms))
    elif kind == "uniform_design":
        rows = _validation_rows(sessions, exp, checks)
        metrics = validation_metrics(rows)
        tables["validation"], tables["reductions"] = metrics, reductions(metrics)
        names = [c for _ in exp["payloads_kg"] for c in exp["controllers"]]
        for s, name in zip(sessions, names):   # each session ran the scenario's controller section
            c = asdict(Controller.from_section(name, scenario["controller"]))
            c.pop("mode")
            logged = s["params"]["compensator"]
            checks.setdefault("controller_parameters", []).append(max(abs(v - float(logged[k])) for k, v in c.items()))
    elif kind == "campaign":
        from ..outputs.metrics import load_sensitivity
        from ..outputs.report import design_table

        data = _identification(sessions[0], exp, "identification", checks)
        plain = fit(data, L4, L5, model="radius", **geoms)
        paper = fit(data, L4, L5, model="plain", **geoms)
        tables["identified"] = {"delta_r4_mm": float(plain.beta[0]), "delta_r5_mm": float(plain.beta[1]),
                                "std_err_mm": plain.std_err.tolist(), "ci95_mm": plain.ci95().tolist(),
                                "fit": {**fit_summary(plain),
                                        "compensated_model": compensated_model_text(plain.beta, L4, L5)}}
        tables["identified_paper_model"] = fit_summary(paper)
        extended = fit(data, L4, L5, model="extended", **geoms) if "extended" in exp["controllers"] else None
        if extended is not None:
            tables["identified_extended"] = fit_summary(extended)
        val = sessions[1:]
        load_fit = None
        if "load_aware" in exp["controllers"]:
            loaded = _identification(sessions[1], exp, "identification at rated load", checks)
            both = IdentificationData(*(np.concatenate([getattr(data, k), getattr(loaded, k)]) for k in
                                        ("layer", "target_pitch_rad", "target_roll_rad", "actual_pitch_rad",
                                         "actual_roll_rad", "stroke_mm", "payload_kg")))
            load_fit = fit(both, L4, L5, model="load", **geoms)
            tables["identified_load_model"] = fit_summary(load_fit)
            val = sessions[2:]
        rows = _validation_rows(val, exp, checks)
        metrics = validation_metrics(rows, "measured")
        tables["validation"] = metrics
        tables["validation_true_pose"] = validation_metrics(rows, "true")
        tables["reductions"] = reductions(metrics)
        tables["load_sensitivity"] = load_sensitivity(metrics)
        tables["design"] = design_table(uniform_design(exp["runs"], 2))
        names = [c for _ in exp["payloads_kg"] for c in exp["controllers"]]
        for p in _controller_params(val, names, plain, extended, load_fit):
            checks.setdefault("controller_parameters", []).append(
                max(abs(p["from_fit"][k] - p["logged"][k]) for k in p["from_fit"]))
    elif kind == "trajectory":
        tables["points"] = _trajectory_points(log, sessions[0], exp, run, scenario)
    else:
        raise AuditError(f"kind {kind!r} cannot be audited")
    if kind != "trajectory":
        checks["moves_channel"] = [_moves_deviation(log, sessions, float(run["step_s"]))]
    checks["tf_channel"] = [_tf_deviation(log)]
    return tables, {k: float(max(v)) if v else 0.0 for k, v in checks.items()}


#: /moves fields rebuilt from the raw signals (times from the move's steps)
_MOVE_VALUES = ("target_pitch_rad", "target_roll_rad", "pitch_rad", "roll_rad", "pitch_measured_rad",
                "roll_measured_rad", "stroke_pitch_mm", "stroke_roll_mm", "payload_kg")


def _moves_deviation(log, sessions: list[dict], step_s: float) -> float:
    """Largest deviation of the /moves "move" records from the moves rebuilt from the raw signals (inf when
    their number, session, settled flag or step times differ): the channel is checked, never used."""
    ch = log.topic("/moves")
    logged = [m for m in (ch[0].messages if ch else []) if m.kind == "move"]
    rebuilt = [(si, m) for si, s in enumerate(sessions) for m in s["moves"]]
    if len(logged) != len(rebuilt):
        return math.inf
    worst = 0.0
    step_ns = step_s * 1e9
    for rec, (si, m) in zip(logged, rebuilt):
        w = int(round((rec.window_end_ns - rec.window_start_ns) / step_ns)) + 1
        if (rec.session != si or bool(rec.settled) != m["settled"]
                or abs(rec.move_start_ns - (m["start_step"] - 1) * step_ns) > 1
                or abs(rec.window_end_ns - m["end_step"] * step_ns) > 1 or w < 1):
            return math.inf
        for k in _MOVE_VALUES:
            a, b = float(getattr(rec, k)), float(m[k])
            if not (a == b or (math.isnan(a) and math.isnan(b))):
                worst = max(worst, abs(a - b))
    return worst


def _tf_deviation(log) -> float:
    """Largest deviation of /tf's rotations from the table's logged true pitch and roll (quaternion of pitch
    about y, then roll about the pitched x): inf when the count differs."""
    from ..outputs.logsetup import table_quaternions

    tf, table = log.topic("/tf"), log.fmu("table")
    if not tf or table is None:
        return math.inf if tf else 0.0
    msgs = tf[0].messages
    if len(msgs) != len(table.times_ns):
        return math.inf
    want = table_quaternions(np.asarray(table.columns["pitch_rad"]), np.asarray(table.columns["roll_rad"]))
    if _tf_bytes_are(msgs, np.asarray(tf[0].times_ns, dtype=np.int64), want):
        return 0.0      # byte for byte the logger's encoding of these rotations: they decode to exactly ``want``
    q = np.array([(m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w) for m in msgs], dtype=float)
    d = np.abs(q - want)
    return float(np.max(d)) if d.size else 0.0


def _tf_bytes_are(msgs, times_ns: np.ndarray, rotations: np.ndarray) -> bool:
    """Are the /tf messages' bytes exactly what the logger writes for these rotations (zero translation, the
    frames of the first message) at these times? Then they decode to exactly those rotations."""
    from ...log.proto import FrameTransformEncoder

    raw = getattr(msgs, "raw", None)
    if raw is None or not len(times_ns) or times_ns.min() < 0:
        return False
    flat, _starts, size = raw
    first = msgs.decode_one(0)
    enc = FrameTransformEncoder(first.parent_frame_id, first.child_frame_id)
    runs = enc.encode_runs(times_ns, np.zeros((len(times_ns), 3)), rotations)
    widths = np.concatenate([np.full(b - a, data.shape[1], np.int64) for a, b, data in runs])
    if not np.array_equal(widths, size):
        return False
    return bool(np.array_equal(np.concatenate([data.reshape(-1) for _, _, data in runs]), flat))


def _trajectory_points(log, session, exp, run, scenario) -> list[dict]:
    """Trajectory rows: the pose at the end of each point's segment (the next point's time, or the last point's
    time + max(hold_s, 0.5 s))."""
    table, comp = log.fmu("table"), log.fmu("compensator")
    step_s = float(run["step_s"])
    pts = exp["points"]
    out = []
    for i, (t, p, r) in enumerate(pts):
        end = pts[i + 1][0] if i + 1 < len(pts) else t + max(run["hold_s"], 0.5)
        j = max(1, math.ceil(end / step_s - 1e-9))   # the first session step at or after the segment's end
        k = session["first"] - 1 + j
        if k > session["last"]:
            raise AuditError(f"trajectory point {i}: the log ends before its segment does")
        out.append({"time_s": j * step_s,
                    "target_pitch_deg": math.degrees(comp.columns["target_pitch_rad"][k]),
                    "target_roll_deg": math.degrees(comp.columns["target_roll_rad"][k]),
                    **{f"{a}_deg": math.degrees(table.columns[f"{a}_rad"][k])
                       for a in ("pitch", "roll", "pitch_measured", "roll_measured")}})
    return out


# -- comparison -----------------------------------------------------------------------------------------------
def compare(a, b, path: str = "") -> tuple[float, str, int]:
    """Largest relative difference between two JSON trees (inf for a structural or text difference), where it
    is, and the number of numbers compared. Relative difference = |a − b| / max(|a|, |b|) (0 when equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        worst, where, n = 0.0, path, 0
        for k in a:
            if k not in b:
                return math.inf, f"{path}.{k} missing in the report", n
            d, w, m = compare(a[k], b[k], f"{path}.{k}")
            n += m
            if d > worst:
                worst, where = d, w
        return worst, where, n
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return math.inf, f"{path}: {len(a)} entries recomputed, {len(b)} in the report", 0
        worst, where, n = 0.0, path, 0
        for i, (x, y) in enumerate(zip(a, b)):
            d, w, m = compare(x, y, f"{path}[{i}]")
            n += m
            if d > worst:
                worst, where = d, w
        return worst, where, n
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None or isinstance(a, str) or isinstance(b, str):
        return (0.0 if a == b else math.inf), path, 0
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        fa, fb = float(a), float(b)
        if fa == fb or (math.isnan(fa) and math.isnan(fb)):
            return 0.0, path, 1
        scale = max(abs(fa), abs(fb))
        return (abs(fa - fb) / scale if math.isfinite(scale) else math.inf), path, 1
    return (0.0 if a == b else math.inf), path, 0


def _ok(a, b) -> bool:
    """True when every number of a matches b within the tolerance (and everything else is equal)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and all(k in b and _ok(v, b[k]) for k, v in a.items())
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_ok(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None or isinstance(a, str) or isinstance(b, str):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        fa, fb = float(a), float(b)
        return fa == fb or (math.isnan(fa) and math.isnan(fb)) or \
            abs(fa - fb) <= ABS_TOL + REL_TOL * max(abs(fa), abs(fb))
    return a == b




def _report_of(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        for att in make_reader(fh).iter_attachments():
            if att.name == "report.json":
                return json.loads(att.data)
    return None


def _attachments(path: Path) -> dict:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return {a.name: a.data for a in make_reader(fh).iter_attachments()}


def _plant_of(sessions: list[dict]) -> dict:
    """The plant (``PlantParams`` fields) the table FMU of the first session ran with (/params)."""
    from dataclasses import fields

    from ...core.geometry import PlantParams

    table = sessions[0]["params"].get("table")
    if table is None:
        raise AuditError("/params has no table record")
    out = {}
    for f in fields(PlantParams):
        if f.name not in table:
            raise AuditError(f"/params: the table has no parameter {f.name}")
        v = table[f.name]
        out[f.name] = int(v) if f.type in (int, "int") else float(v)
    return out


def _truth_flags(ci95, truth: dict) -> list[bool]:
    return [bool(lo <= t <= hi) for (lo, hi), t in zip(ci95, (truth["delta_r4_mm"], truth["delta_r5_mm"]))]


def _analysis_settings(stated: dict, seed: int):
    """The settings a report's ``analysis`` states, bounded like ``twin analyze``'s options before any work."""
    from ..experiments.analyze import AnalysisSettings
    from ..inputs.scenario import LIMITS

    p, classes = stated["pitch"], stated["monte_carlo"]["classes"]
    settings = AnalysisSettings(
        stroke_step_mm=float(p["grid"]["stroke_step_mm"]),
        delta_min_mm=float(p["independent_error"]["delta_range_mm"][0]),
        delta_max_mm=float(p["independent_error"]["delta_range_mm"][1]),
        delta_points=int(p["grid"]["n_params"]),
        delta_r_min_mm=float(p["coupling_error"]["delta_r_range_mm"][0]),
        delta_r_max_mm=float(p["coupling_error"]["delta_r_range_mm"][1]),
        bound_percent=float(p["bound_percent"]), mc_tolerances_mm=tuple(float(c["tolerance_mm"]) for c in classes),
        mc_tables=int(classes[0]["n_tables"]), mc_spec_deg=float(classes[0]["spec_deg"]), seed=int(seed))
    for option, value in (("analyze --stroke-step", settings.stroke_step_mm), ("analyze --bound",
                          settings.bound_percent), ("analyze --mc-tables", settings.mc_tables)):
        if (msg := LIMITS[option].problem(value)):
            raise AuditError(f"analysis settings: {option[10:]} {msg}")
    if not (2 <= settings.delta_points <= 1001 and 1 <= len(classes) <= 10 and all(
            abs(x) <= 5.0 for x in (settings.delta_min_mm, settings.delta_max_mm, settings.delta_r_min_mm,
                                    settings.delta_r_max_mm, *settings.mc_tolerances_mm))):
        raise AuditError("analysis settings beyond the limits of twin analyze (≤ 1001 error points, ≤ 10 "
                         "tolerance classes, errors within ±5 mm)")
    return settings


def _expected_claims(kind: str, scenario: dict, report: dict, tables: dict, plant: dict | None,
                     attachments: dict, step_s: float) -> tuple[dict, dict]:
    """The values the audit recomputes for the report's keys that are not signal tables, and for each one the
    reason it could not be recomputed (those fail)."""
    from ..outputs.claims import audit_scope
    from ..outputs.report import PERCENT_ERROR_NOTE, design_table, figure_names
    from ..experiments.run import plant_truth
    from ..inputs.scenario import ScenarioError, parse_scenario

    want, cannot = {"kind": kind}, {}
    partial = bool(report.get("partial"))
    want["audit_scope"] = audit_scope(report, partial=partial)
    # the scenario: the attached file parsed again with the logged overrides = the parameters metadata
    try:
        text = attachments["scenario.toml"].decode()
        # the table the run used (--table, or the file's own table = "FILE", which only the run could resolve) is
        # the logged one; /params and the re-execution tie it to the signals
        ran_on = log_table(scenario)
        again = json.loads(json.dumps(parse_scenario(text, "scenario.toml", scenario.get("overrides"),
                                                     table=ran_on).as_dict()))
        if again != scenario:
            d, where, _ = compare(again, scenario, "scenario")
            cannot["scenario"] = f"the parameters metadata differs from the attached scenario.toml at {where}"
        elif plant is not None and any(scenario["plant"].get(k) != v for k, v in plant.items()):
            k = next(k for k, v in plant.items() if scenario["plant"].get(k) != v)
            cannot["scenario"] = (f"plant.{k} = {scenario['plant'].get(k)!r} in the scenario, the table ran with "
                                  f"{plant[k]!r} (/params)")
        elif scenario.get("kind") != kind:
            cannot["scenario"] = f"the scenario's kind {scenario.get('kind')!r} is not the run's kind {kind!r}"
        elif float(scenario["run"]["step_s"]) != step_s:
            cannot["scenario"] = f"run.step_s {scenario['run']['step_s']!r} is not the run's step {step_s!r}"
        else:
            want["scenario"] = again
    except (KeyError, UnicodeDecodeError, ScenarioError, ValueError, TypeError) as exc:
        cannot["scenario"] = f"the attached scenario.toml does not give the scenario: {str(exc)[:200]}"
    if plant is not None:
        from ...core.geometry import PlantParams

        truth = plant_truth(PlantParams(**plant))
        if "truth" in report:
            want["truth"] = truth
        ci = tables.get("identified", {}).get("ci95_mm")
        if kind == "campaign" and ci is not None:
            want["truth_within_ci95"] = _truth_flags(ci, truth)
            paper = tables.get("identified_paper_model")
            if paper is not None:
                paper["truth_within_ci95"] = _truth_flags(paper["ci95_mm"], truth)
    exp = scenario.get("experiment", {})
    if "design" in report and "design" not in tables and "runs" in exp:
        want["design"] = design_table(uniform_design(int(exp["runs"]), 2))
    if "percent_error_note" in report:
        want["percent_error_note"] = PERCENT_ERROR_NOTE
    if "figures" in report and "payloads_kg" in exp:
        want["figures"] = figure_names(exp["payloads_kg"])
    if "analysis" in report:
        try:
            from ..experiments.analyze import run_analysis

            settings = _analysis_settings(report["analysis"], scenario["run"]["seed"])
            table = log_table(scenario)
            an = run_analysis(settings, None, table)   # the log's own table
            want["analysis"] = json.loads(json.dumps({k: an[k] for k in ("pitch", "roll", "monte_carlo")},
                                                     default=json_default))
        except (AuditError, KeyError, IndexError, TypeError, ValueError) as exc:
            cannot["analysis"] = f"the analysis cannot be redone from the settings it states: {str(exc)[:200]}"
    return want, cannot


def _lost_spans(log, run_end_steps: int, step_s: float) -> list[tuple[int, int]]:
    """The [first, last] step ranges of 0 … steps − 1 missing from /fmu/table (a recovered log); no allocation
    by the step count."""
    table = log.fmu("table")
    k = np.zeros(0, dtype=np.int64) if table is None else \
        np.rint(np.asarray(table.times_ns, dtype=np.int64) / (step_s * 1e9)).astype(np.int64)
    u = np.unique(k[(k >= 0) & (k < run_end_steps)])
    starts, ends = np.r_[0, u + 1], np.r_[u - 1, run_end_steps - 1]
    return [(int(a), int(b)) for a, b in zip(starts, ends) if a <= b]


#: report keys rebuilt from the raw /fmu/* signals (a recovered log with lost steps cannot rebuild them)
SIGNAL_KEYS = ("identified", "identified_paper_model", "identified_extended", "identified_load_model",
               "truth_within_ci95", "validation", "validation_true_pose", "reductions", "load_sensitivity", "points")


def _fmi_version(fmu: bytes | None) -> int:
    """2 or 3: the FMI version of an attached FMU (its modelDescription's ``fmiVersion``; 2 when unreadable)."""
    import io
    import re
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(fmu or b"")) as z:
            head = z.read("modelDescription.xml")[:4096].decode("utf-8", "replace")
    except (zipfile.BadZipFile, KeyError, OSError):
        return 2
    m = re.search(r'fmiVersion="(\d)', head)
    return 3 if m and m.group(1) == "3" else 2


def _provenance(attachments: dict, commit: str) -> dict:
    """Are the attached FMUs and SSP byte for byte the ones this twin builds from its sources? (The builds are
    reproducible, ``twin.fmu.reproducible``.) The re-execution shows that the attached FMUs give the logged
    signals; this shows that they are the project's FMUs, not ones made to give those signals."""
    from ..session.twin_system import ensure_fmus

    try:
        paths = ensure_fmus(fmi=_fmi_version(attachments.get("SwingTable.fmu")))
        built = {p.name: p.read_bytes() for p in paths.values()}
    except Exception as exc:   # no compiler, an unusable cache folder, a missing pythonfmu, …
        from ..session.dependencies import dependency_problem

        why = dependency_problem(exc) or f"{type(exc).__name__}: {str(exc)[:160]}"
        return {"ok": None, "detail": f"not checked: this twin cannot build its FMUs here ({why})"}
    differ = sorted(name for name, data in built.items() if attachments.get(name) != data)
    if differ:
        return {"ok": False, "differ": differ,
                "detail": f"the attached {', '.join(differ)} differ from what this twin builds from its sources "
                          f"(the run names git commit {commit}): the FMUs that ran are not this project's"}
    return {"ok": True, "detail": f"the attached {', '.join(sorted(built))} are byte for byte what this twin builds "
                                  f"from its sources"}


def _depends_on(kind: str, key: str, scenario: dict, n_sessions: int) -> set[int]:
    """The sessions a signal claim is rebuilt from (a campaign's validation uses the controllers fitted in the
    identification sessions, so it depends on every session)."""
    every = set(range(n_sessions))
    if kind in ("identification", "trajectory"):
        return {0}
    if kind == "campaign" and key in ("identified", "identified_paper_model", "identified_extended",
                                      "truth_within_ci95"):
        return {0}
    if kind == "campaign" and key == "identified_load_model":
        return {0, 1}
    return every


def audit(path: Path, resimulate: bool = True) -> dict:
    """Verify the log; rebuild every claim of its attached report from the raw signals, /params, the attached
    scenario and the code; compare; re-execute the attached FMUs (``resimulate``). Returns the verdict
    (``ok``), ``tables`` (the signal tables), ``claims`` (every report key: pass / fail / not audited / lost,
    with how or why), ``checks`` (consistency), ``resimulation``, ``recovered`` and ``verdict`` text."""
    from ..outputs.claims import claim_rule

    path = Path(path)
    chunks = chunk_data_for(path)   # the messages of every chunk, collected while verify reads them (one pass)
    checks = verify(path, on_chunk=chunks.add)
    failed = [f"{c.name}: {c.detail}" for c in checks if not c.ok]
    out = {"log": str(path), "verified": not failed, "verify_failures": failed, "rel_tol": REL_TOL,
           "abs_tol": ABS_TOL, "tables": {}, "claims": {}, "checks": {}, "resimulation": None, "recovered": None,
           "provenance": None, "ok": False, "verdict": "MISMATCH"}
    if failed:
        out["error"] = "the log fails twin verify"
        return out
    try:
        report = _report_of(path)
    except ValueError as exc:
        out["error"] = f"the attached report.json is not JSON: {exc}"
        return out
    if not isinstance(report, dict):
        out["error"] = ("no report.json attached to the log (the run did not finish its report)" if report is None
                        else "the attached report.json is not a JSON object")
        return out
    log = read_log(path, chunks)
    del chunks
    attachments = _attachments(path)
    try:
        scenario = _unflatten(log.metadata.get("parameters", {}))
        kind = str(log.metadata.get("run", {}).get("kind", scenario.get("kind")))
        step_s = float(log.metadata["run"]["step_size_s"])
        steps = int(log.metadata.get("run_end", {}).get("steps", "0"))
        sessions = _sessions(log)
    except (AuditError, KeyError, TypeError, ValueError) as exc:
        out["error"] = f"cannot read the run from the log: {exc}"
        return out
    partial = bool(report.get("partial"))
    spans = _lost_spans(log, steps, step_s) if "recovered" in log.metadata else []
    n_lost = sum(b - a + 1 for a, b in spans)
    lost_note = None
    if "recovered" in log.metadata:
        rec = log.metadata["recovered"]
        session_steps = np.array([int(round(s["t_ns"] / (step_s * 1e9))) for s in sessions])
        # a step k > 0 belongs to the last session whose /params step is before it
        in_sessions = sorted({max(0, int(np.searchsorted(session_steps, k, side="left")) - 1)
                              for a, b in spans for k in (a, b)} |
                             {i for a, b in spans for i, st in enumerate(session_steps) if a <= st < b})
        out["recovered"] = {"source": rec.get("source"), "source_sha256": rec.get("source_sha256"),
                            "lost_messages": rec.get("lost_messages"), "lost_steps": int(n_lost),
                            "lost_step_ranges": spans[:20], "sessions": in_sessions}
        if n_lost:
            shown = ", ".join(f"{a}–{b} (t = {a * step_s:.3f}–{b * step_s:.3f} s)" for a, b in spans[:4])
            lost_note = (f"depends on lost messages: steps {shown} of session(s) "
                         f"{', '.join(map(str, in_sessions))} are not in this recovered log")
    plant, tables, consistency, error = None, {}, {}, None
    try:
        plant = _plant_of(sessions)
    except AuditError as exc:
        error = str(exc)
    if not n_lost and not partial and error is None:
        try:
            scen = dict(scenario)
            scen["plant"] = {**scenario.get("plant", {}), "L4_mm": plant["L4_mm"], "L5_mm": plant["L5_mm"]}
            tables, consistency = recompute(log, scen)
        except (AuditError, KeyError, IndexError, TypeError, ValueError) as exc:   # a log of another shape
            error = f"cannot rebuild the run from the log: {exc}"
    tables = json.loads(json.dumps(tables, default=json_default))   # the report's JSON types
    want, cannot = _expected_claims(kind, scenario, report, tables, plant, attachments, step_s)
    ok = error is None and not n_lost and not partial
    for name, table in tables.items():
        if name not in report:
            out["tables"][name] = {"ok": False, "max_rel_diff": None, "where": "missing in the report", "numbers": 0}
            ok = False
            continue
        d, where, n = compare(table, report[name], name)
        d2, where2, _ = compare(report[name], table, name)   # and nothing in the report that is not recomputed
        good = _ok(table, report[name]) and _ok(report[name], table)
        if d2 > d:
            d, where = d2, where2.replace("missing in the report", "in the report, not recomputed")
        ok &= good
        out["tables"][name] = {"ok": good, "max_rel_diff": d, "where": where, "numbers": n}
    for key in report:
        rule = claim_rule(key, partial)
        if rule is None:
            out["claims"][key] = {"status": "fail", "why": "a claim the audit does not know (neither recomputed "
                                                           "nor declared not audited)"}
            ok = False
        elif rule[0] == "not audited":
            out["claims"][key] = {"status": "not audited", "why": rule[1]}
        elif lost_note is not None and key in SIGNAL_KEYS:
            needs = _depends_on(kind, key, scenario, len(sessions))
            hit = sorted(needs & set(out["recovered"]["sessions"]))
            if hit:
                out["claims"][key] = {"status": "lost", "why": lost_note, "sessions": hit}
            else:
                out["claims"][key] = {"status": "not audited", "why": (
                    f"depends only on session(s) {', '.join(map(str, sorted(needs)))}, which lost nothing, but the "
                    f"audit rebuilds results only from a log with every step")}
        elif key in tables:
            t = out["tables"][key]
            out["claims"][key] = {"status": "pass" if t["ok"] else "fail", "how": rule[1],
                                  **({} if t["ok"] else {"where": t["where"]})}
        elif key in want:
            d, where, _ = compare(want[key], report[key], key)
            d2, where2, _ = compare(report[key], want[key], key)
            good = _ok(want[key], report[key]) and _ok(report[key], want[key])
            ok &= good
            out["claims"][key] = {"status": "pass" if good else "fail", "how": rule[1],
                                  **({} if good else {"where": where if d >= d2 else where2})}
        else:
            why = cannot.get(key) or error or "not recomputed for this log"
            out["claims"][key] = {"status": "fail", "how": rule[1], "why": why}
            ok = False
    for key in tables:   # a recomputed table the report lacks
        if key not in report:
            out["claims"][key] = {"status": "fail", "why": "recomputed from the log, missing in the report"}
    for name, dev in consistency.items():
        good = dev <= ABS_TOL + 1e-12
        ok &= good
        out["checks"][name] = {"ok": good, "max_abs_diff": dev}
    if error is not None:
        out["error"] = error
    out["provenance"] = _provenance(attachments, log.metadata.get("run", {}).get("git_commit", "?"))
    ok &= out["provenance"]["ok"] is not False
    if resimulate:
        from .resimulate import ResimulationError, resimulate as run_again

        try:
            r = run_again(path, log)
        except ResimulationError as exc:
            r = {"ok": False, "error": str(exc)}
        out["resimulation"] = r
        ok &= bool(r["ok"])
    else:
        out["resimulation"] = {"ok": None, "skipped": "--no-resimulate"}
    out["ok"] = bool(ok)
    if ok:
        out["verdict"] = "OK"
    elif n_lost or partial:
        out["verdict"] = "NOT CERTIFIED"
    return out


def human_text(result: dict) -> str:
    lines = []
    if not result["verified"]:
        lines += [f"FAIL verify       {f}" for f in result["verify_failures"]]
    for name, t in result["tables"].items():
        d = t["max_rel_diff"]
        lines.append(f"{'PASS' if t['ok'] else 'FAIL'} {name:<24s} {t['numbers']:5d} numbers, largest relative "
                     f"difference {'—' if d is None else format(d, '.3g')}" + ("" if t["ok"] else f" at {t['where']}"))
    for name, c in result["checks"].items():
        lines.append(f"{'PASS' if c['ok'] else 'FAIL'} {name:<24s} largest deviation {c['max_abs_diff']:.3g}")
    label = {"pass": "PASS", "fail": "FAIL", "not audited": "NOT AUDITED", "lost": "LOST"}
    for name, c in result.get("claims", {}).items():
        if name in result["tables"] and c["status"] in ("pass", "fail"):
            continue
        detail = c.get("where") or c.get("why") or c.get("how", "")
        lines.append(f"{label[c['status']]} {name:<24s} {detail}")
    r = result.get("resimulation")
    if r is not None:
        if r.get("skipped"):
            lines.append(f"SKIP resimulation           {r['skipped']}")
        elif r.get("error"):
            lines.append(f"FAIL resimulation           {r['error']}")
        elif r.get("lost_from_step") is not None and r["first_difference"] is None:
            lines.append(f"LOST resimulation           steps 0 … {r['lost_from_step'] - 1} reproduced bit for bit; step "
                         f"{r['lost_from_step']} is the first one this recovered log lacks (the FMUs' state after "
                         f"it is unknown)")
        elif r["ok"]:
            lines.append(f"PASS resimulation           {r['steps']} steps of {r['sessions']} sessions, {r['values']} "
                         f"values bit for bit ({r['wall_clock_s']:.1f} s)")
        else:
            d = r["first_difference"]
            lines.append(f"FAIL resimulation           first difference at step {d['step']} (t = {d['time_s']:.3f} s, "
                         f"session {d['session']}): {d['channel']} {d['field']} logged {d['logged_bits']}, "
                         f"resimulated {d['resimulated_bits']}")
    prov = result.get("provenance")
    if prov is not None:
        lines.append(f"{({True: 'PASS', False: 'FAIL', None: 'NOTE'})[prov['ok']]} fmu_provenance          "
                     f"{prov['detail']}")
    rec = result.get("recovered")
    if rec is not None:
        lines.append(f"NOTE recovered              from {rec['source']} (SHA-256 {str(rec['source_sha256'])[:16]}…): "
                     f"{rec['lost_steps']} steps lost; results that depend on them are not certified")
    if result.get("error"):
        lines.append(f"error: {result['error']}")
    lines.append(f"verdict: {result.get('verdict', 'OK' if result['ok'] else 'MISMATCH')} ({result['log']}; "
                 f"tolerance {result['rel_tol']:g} relative)")
    return "\n".join(lines)
