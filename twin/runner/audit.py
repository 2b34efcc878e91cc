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
``twin.runner.campaign``; every number is compared with the attached report: a mismatch is
|a − b| > ``REL_TOL`` · max(|a|, |b|) + ``ABS_TOL``, or differing text, booleans, None or list lengths.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..core.design import uniform_design
from ..core.identify import IdentificationData, fit
from ..log.replay import read_log
from ..log.verify import verify
from .campaign import (controller_from_fit, design_targets_deg, identification_targets_deg, reductions,
                       validation_metrics)
from .identification import fit_summary
from .scenario import CONTROLLERS
from .twin_system import CYLINDERS, Controller

REL_TOL = 1e-9
ABS_TOL = 1e-15
MODE_NAME = {v: k for k, v in CONTROLLERS.items()}


class AuditError(ValueError):
    """The log cannot be audited (not a finished hltst-twin run log, no report, inconsistent moves)."""


def _unflatten(params: dict) -> dict:
    out: dict = {}
    for key, text in params.items():
        try:
            value = json.loads(text)
        except ValueError:
            raise AuditError(f"parameters metadata: {key} = {text!r} is not JSON") from None
        section, _, name = key.partition(".")
        if name:
            out.setdefault(section, {})[name] = value
        else:
            out[section] = value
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
    from .table_file import table_from_parameters

    table = table_from_parameters({f"table.{k}": json.dumps(v) for k, v in (scenario.get("table") or {}).items()})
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
        from .report import design_table, load_sensitivity

        data = _identification(sessions[0], exp, "identification", checks)
        plain = fit(data, L4, L5, model="radius", **geoms)
        paper = fit(data, L4, L5, model="plain", **geoms)
        tables["identified"] = {"delta_r4_mm": float(plain.beta[0]), "delta_r5_mm": float(plain.beta[1]),
                                "std_err_mm": plain.std_err.tolist(), "ci95_mm": plain.ci95().tolist(),
                                "fit": fit_summary(plain)}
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
    return tables, {k: float(max(v)) if v else 0.0 for k, v in checks.items()}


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


def _plain(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def _report_of(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        for att in make_reader(fh).iter_attachments():
            if att.name == "report.json":
                return json.loads(att.data)
    return None


def audit(path: Path) -> dict:
    """Verify the log, rebuild its tables from the raw signals, compare with the attached report."""
    path = Path(path)
    checks = verify(path)
    failed = [f"{c.name}: {c.detail}" for c in checks if not c.ok]
    out = {"log": str(path), "verified": not failed, "verify_failures": failed, "rel_tol": REL_TOL,
           "abs_tol": ABS_TOL, "tables": {}, "checks": {}, "ok": False}
    if failed:
        out["error"] = "the log fails twin verify"
        return out
    try:
        report = _report_of(path)
    except ValueError as exc:
        out["error"] = f"the attached report.json is not JSON: {exc}"
        return out
    if report is None:
        out["error"] = "no report.json attached to the log (the run did not finish its report)"
        return out
    log = read_log(path)
    try:
        scenario = _unflatten(log.metadata.get("parameters", {}))
        tables, consistency = recompute(log, scenario)
    except (AuditError, KeyError, IndexError, TypeError, ValueError) as exc:   # a log of another shape
        out["error"] = f"cannot rebuild the run from the log: {exc}"
        return out
    tables = json.loads(json.dumps(tables, default=_plain))   # the report's JSON types
    ok = True
    for name, table in tables.items():
        if name not in report:
            out["tables"][name] = {"ok": False, "max_rel_diff": None, "where": "missing in the report", "numbers": 0}
            ok = False
            continue
        d, where, n = compare(table, report[name], name)
        good = _ok(table, report[name])
        ok &= good
        out["tables"][name] = {"ok": good, "max_rel_diff": d, "where": where, "numbers": n}
    for name, dev in consistency.items():
        good = dev <= ABS_TOL + 1e-12
        ok &= good
        out["checks"][name] = {"ok": good, "max_abs_diff": dev}
    out["ok"] = ok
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
    if result.get("error"):
        lines.append(f"error: {result['error']}")
    lines.append(f"verdict: {'OK' if result['ok'] else 'MISMATCH'} ({result['log']}; tolerance {result['rel_tol']:g} "
                 f"relative)")
    return "\n".join(lines)
