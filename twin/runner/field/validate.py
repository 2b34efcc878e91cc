"""`twin validate`: the campaign report's validation part from a real table's measurements.

Input: one row per validation pose, columns ``controller, payload_kg, target_pitch_deg, target_roll_deg,
measured_pitch_deg, measured_roll_deg`` (any number of controllers and payloads). The metrics are the campaign's
own functions (``metrics.axis_metrics`` through ``validation_metrics``, ``reductions``,
``load_sensitivity``): percent errors (actual − target)/target·100 over targets with |angle| ≥ 0.5°,
mean/max absolute error, RMSE, reductions against the baseline controller, rated ÷ no-load ratios.

Confidence intervals: a percentile bootstrap over poses (``replicates`` resamples, seeded). Within a payload, the
controllers that ran the same targets in the same order are resampled *paired* (one index draw for all of them:
a reduction compares the same poses), the others independently; the rated ÷ no-load ratio resamples the two
payloads independently. Each replicate recomputes the statistic exactly as the point estimate does.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...log.safetext import texts
from ..outputs.metrics import PERCENT_MIN_TARGET_DEG, load_sensitivity, reductions, validation_metrics
from ..inputs.csvtable import read_csv_columns
from ..inputs.data import DataError

NUMERIC = ("payload_kg", "target_pitch_deg", "target_roll_deg", "measured_pitch_deg", "measured_roll_deg")
CI_METRICS = ("mean_error_percent", "mean_abs_error_percent", "max_abs_error_percent", "mean_abs_error_rad",
              "rmse_rad")
CI_REDUCTIONS = ("mean_abs_error_reduction_percent", "mean_abs_error_rad_reduction_percent", "rmse_reduction_percent")


def load_measured_csv(path) -> list[dict]:
    """Rows in the campaign's row format (angles in rad, ``run`` = pose number within its controller/payload).
    Bounded before work by LIMITS "validate: measured poses file" (bytes) and "… rows"."""
    from ..inputs.scenario import LIMITS

    cols, lines = read_csv_columns(path, NUMERIC, ("controller",),
                                   max_bytes=LIMITS["validate: measured poses file"].hi,
                                   max_rows=LIMITS["validate: measured poses rows"].hi,
                                   what="a measured-poses file")
    names: dict[str, int] = {}
    for c, v in zip(cols["controller"], lines):
        if not c:
            raise DataError(f"{path}:{v}: controller: empty name")
        if len(c) > 64:
            raise DataError(f"{path}:{v}: controller: a name of {len(c)} characters; at most 64")
        if c not in names:
            names[c] = v
            if len(names) > LIMITS["validate: controllers"].hi:
                raise DataError(f"{path}:{v}: controller: {c[:40]!r} is controller number {len(names)}; a measured-"
                                f"poses file may name at most {LIMITS['validate: controllers'].hi}")
    bad = np.flatnonzero(cols["payload_kg"] < 0)
    if bad.size:
        raise DataError(f"{path}:{lines[bad[0]]}: payload_kg: {float(cols['payload_kg'][bad[0]])!r} is negative")
    bad = np.flatnonzero(cols["payload_kg"] > LIMITS["load.payload_kg"].hi)
    if bad.size:
        raise DataError(f"{path}:{lines[bad[0]]}: payload_kg: {float(cols['payload_kg'][bad[0]])!r} is beyond "
                        f"{LIMITS['load.payload_kg'].hi:g} kg")
    payloads, first = np.unique(cols["payload_kg"], return_index=True)
    if len(payloads) > LIMITS["validate: payloads"].hi:
        k = np.sort(first)[LIMITS["validate: payloads"].hi]
        raise DataError(f"{path}:{lines[k]}: payload_kg: {float(cols['payload_kg'][k])!r} is payload number "
                        f"{LIMITS['validate: payloads'].hi + 1}; a measured-poses file may hold at most "
                        f"{LIMITS['validate: payloads'].hi}")
    rows, count = [], {}
    for i in range(len(lines)):
        key = (float(cols["payload_kg"][i]), cols["controller"][i])
        count[key] = count.get(key, 0) + 1
        rows.append({"payload_kg": key[0], "controller": key[1], "run": count[key],
                     "target_pitch_rad": math.radians(cols["target_pitch_deg"][i]),
                     "target_roll_rad": math.radians(cols["target_roll_deg"][i]),
                     "pitch_measured_rad": math.radians(cols["measured_pitch_deg"][i]),
                     "roll_measured_rad": math.radians(cols["measured_roll_deg"][i]), "line": int(lines[i])})
    return rows


# -- vectorised statistics of one axis over bootstrap index draws --------------------------------------------
#: Most resampled indices held at once (replicates × poses of one block) [values]: memory of the bootstrap is
#: ~10 arrays of this many values (~80 MiB), whatever the number of poses or replicates.
BLOCK_VALUES = 1 << 20


class _Axis:
    """Per-pose terms of ``metrics.axis_metrics`` for one axis, so a replicate is gathers and sums."""

    def __init__(self, target: np.ndarray, actual: np.ndarray):
        err = actual - target
        self.use = np.abs(np.degrees(target)) >= PERCENT_MIN_TARGET_DEG
        with np.errstate(invalid="ignore", divide="ignore"):
            self.pct = np.where(self.use, err / np.where(self.use, target, 1.0) * 100.0, 0.0)
        self.abs_pct = np.abs(self.pct)
        self.abs_pct_or_inf = np.where(self.use, self.abs_pct, -np.inf)
        self.abs_err = np.abs(err)
        self.err2 = err**2


def _axis_stats(ax: _Axis, idx: np.ndarray) -> dict:
    """The statistics of ``metrics.axis_metrics`` for each row of ``idx`` (b × n indices) at once."""
    n_use = ax.use[idx].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_pct = np.where(n_use > 0, ax.pct[idx].sum(axis=1) / n_use, np.nan)
        mean_abs_pct = np.where(n_use > 0, ax.abs_pct[idx].sum(axis=1) / n_use, np.nan)
    max_abs_pct = np.where(n_use > 0, np.max(ax.abs_pct_or_inf[idx], axis=1), np.nan)
    return {"mean_error_percent": mean_pct, "mean_abs_error_percent": mean_abs_pct,
            "max_abs_error_percent": max_abs_pct, "mean_abs_error_rad": np.mean(ax.abs_err[idx], axis=1),
            "rmse_rad": np.sqrt(np.mean(ax.err2[idx], axis=1))}


def _blocks(replicates: int, n: int):
    """Replicate counts of the blocks (each at most ``BLOCK_VALUES`` indices, at least one replicate)."""
    b = max(1, min(replicates, BLOCK_VALUES // max(n, 1)))
    done = 0
    while done < replicates:
        k = min(b, replicates - done)
        yield k
        done += k


def _resampled(rng, n: int, replicates: int, axes: dict) -> dict:
    """{key: {metric: array(replicates)}} for every (key → _Axis) resampled with the same index draws, drawn
    block by block (the same draws, in the same order, as one replicates × n draw)."""
    parts = {key: [] for key in axes}
    for k in _blocks(replicates, n):
        idx = rng.integers(0, n, size=(k, n))
        for key, ax in axes.items():
            parts[key].append(_axis_stats(ax, idx))
    return {key: {m: np.concatenate([p[m] for p in ps]) for m in ps[0]} for key, ps in parts.items()}


def _ci(samples: np.ndarray) -> list | None:
    s = np.asarray(samples, dtype=float)
    s = s[np.isfinite(s)]
    if s.size < 2:
        return None
    return [float(np.percentile(s, 2.5)), float(np.percentile(s, 97.5))]


def _reduction(m: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(b != 0, (1.0 - m / b) * 100.0, np.nan)


def bootstrap(rows: list[dict], baseline: str | None, replicates: int, seed: int) -> dict:
    """Bootstrap replicates of every statistic: {(payload, controller, axis): {metric: array(B)}}, the reductions'
    replicates {(payload, controller, axis): {key: array(B)}}, and which payloads were resampled paired."""
    rng = np.random.default_rng(seed)
    groups: dict = {}
    for r in rows:
        groups.setdefault(r["payload_kg"], {}).setdefault(r["controller"], []).append(r)
    stats, paired = {}, {}
    for payload, by_ctrl in groups.items():
        ref = next(iter(by_ctrl.values()))
        same = all(len(g) == len(ref) and all(abs(x["target_pitch_rad"] - y["target_pitch_rad"]) < 1e-12 and
                                              abs(x["target_roll_rad"] - y["target_roll_rad"]) < 1e-12
                                              for x, y in zip(g, ref)) for g in by_ctrl.values())
        paired[payload] = bool(same and len(by_ctrl) > 1)

        def axes_of(ctrl, g):
            return {(payload, ctrl, axis): _Axis(np.array([r[f"target_{axis}_rad"] for r in g]),
                                                 np.array([r[f"{axis}_measured_rad"] for r in g]))
                    for axis in ("pitch", "roll")}

        if same:   # one index draw for every controller of this payload
            axes = {k: v for ctrl, g in by_ctrl.items() for k, v in axes_of(ctrl, g).items()}
            stats.update(_resampled(rng, len(ref), replicates, axes))
        else:
            for ctrl, g in by_ctrl.items():
                stats.update(_resampled(rng, len(g), replicates, axes_of(ctrl, g)))
    reds = {}
    if baseline is not None:
        for (payload, ctrl, axis), s in stats.items():
            b = stats.get((payload, baseline, axis))
            if ctrl == baseline or b is None:
                continue
            reds[(payload, ctrl, axis)] = {
                "mean_abs_error_reduction_percent": _reduction(s["mean_abs_error_percent"], b["mean_abs_error_percent"]),
                "mean_abs_error_rad_reduction_percent": _reduction(s["mean_abs_error_rad"], b["mean_abs_error_rad"]),
                "rmse_reduction_percent": _reduction(s["rmse_rad"], b["rmse_rad"])}
    return {"stats": stats, "reductions": reds, "paired": paired}


def run_validate(rows: list[dict], baseline: str = "linear", replicates: int = 2000, seed: int = 0,
                 out_dir: Path | None = None) -> dict:
    """The validation report of measured rows; with ``out_dir`` also validation.json and the PNG figures."""

    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    payloads = sorted({r["payload_kg"] for r in rows})
    metrics = validation_metrics(rows, "measured")
    base = baseline if baseline in controllers else None
    reds = reductions(metrics, base) if base else []
    # ratios and figures over the controllers measured at every payload
    present = {(m["payload_kg"], m["controller"]) for m in metrics}
    complete = [c for c in controllers if all((p, c) in present for p in payloads)]
    ratios = load_sensitivity([m for m in metrics if m["controller"] in complete])
    boot = bootstrap(rows, base, replicates, seed) if replicates > 0 else None
    if boot:
        for m in metrics:
            s = boot["stats"][(m["payload_kg"], m["controller"], m["axis"])]
            m["ci95"] = {k: _ci(s[k]) for k in CI_METRICS}
        for r in reds:
            s = boot["reductions"][(r["payload_kg"], r["controller"], r["axis"])]
            r["ci95"] = {k: _ci(s[k]) for k in CI_REDUCTIONS}
        for q in ratios:
            hi = boot["stats"][(q["payload_kg"], q["controller"], q["axis"])]["mean_abs_error_percent"]
            lo = boot["stats"][(payloads[0], q["controller"], q["axis"])]["mean_abs_error_percent"]
            with np.errstate(invalid="ignore", divide="ignore"):
                q["ci95"] = _ci(hi / lo)
    result = {
        "rows": len(rows),
        "controllers": controllers,
        "payloads_kg": sorted({r["payload_kg"] for r in rows}),
        "baseline": base,
        "validation": metrics,
        "reductions": reds,
        "load_sensitivity": ratios,
        "bootstrap": {"replicates": replicates, "seed": seed, "confidence": 0.95, "method": "percentile",
                      "paired_payloads_kg": [p for p, v in (boot["paired"].items() if boot else []) if v]},
        "percent_error_note": (f"percent errors are (measured − target)/target × 100 per axis, over targets with "
                               f"|angle| ≥ {PERCENT_MIN_TARGET_DEG}°; smaller targets count in RMSE and absolute "
                               f"errors only"),
    }
    notes = []
    if baseline and base is None:
        notes.append(f"no controller named {baseline!r} in the data: no reductions")
    if len(complete) < len(controllers):
        notes.append(f"controllers {', '.join(c for c in controllers if c not in complete)} were not measured at "
                     f"every payload: left out of the rated ÷ no-load ratios and the figures")
    if notes:
        result["note"] = "; ".join(notes)
    if out_dir is not None:
        result["figures"] = write_outputs(Path(out_dir), [r for r in rows if r["controller"] in complete],
                                          [m for m in metrics if m["controller"] in complete], result)
    return result


def write_outputs(out: Path, rows: list[dict], metrics: list[dict], result: dict) -> list[str]:
    """validation.json and the Fig. 11/12-style PNGs, each written atomically (``write_atomic``)."""
    import json

    from ...log.atomic import write_atomic
    from ..outputs.report import validation_figures

    out.mkdir(parents=True, exist_ok=True)
    figs = validation_figures(out, rows, metrics) if rows else []
    write_atomic(out / "validation.json", json.dumps(texts({**result, "figures": figs}), indent=2))
    return figs


def human_text(result: dict) -> list[str]:
    def f(v, spec=".3f"):
        return "—" if v is None else format(v, spec)

    def ci(m, key, scale=1.0, spec=".3f"):
        c = (m.get("ci95") or {}).get(key)
        return "" if not c else f" [{c[0] * scale:{spec}}, {c[1] * scale:{spec}}]"

    lines = [f"{result['rows']} poses, controllers {', '.join(result['controllers'])}, payloads "
             f"{', '.join(f'{p:g}' for p in result['payloads_kg'])} kg; 95 % CIs: bootstrap over poses, "
             f"{result['bootstrap']['replicates']} replicates, seed {result['bootstrap']['seed']}"]
    for m in result["validation"]:
        lines.append(f"{m['payload_kg']:6g} kg {m['controller']:<12s} {m['axis']:<5s} mean |err| "
                     f"{f(m['mean_abs_error_percent'])} %{ci(m, 'mean_abs_error_percent')}  max |err| "
                     f"{f(m['max_abs_error_percent'])} %  RMSE {math.degrees(m['rmse_rad']):.5f} deg"
                     f"{ci(m, 'rmse_rad', math.degrees(1.0), '.5f')}")
    for r in result["reductions"]:
        lines.append(f"{r['payload_kg']:6g} kg {r['controller']:<12s} {r['axis']:<5s} reduction of mean |err| vs "
                     f"{r['baseline']}: {f(r['mean_abs_error_reduction_percent'], '.2f')} %"
                     f"{ci(r, 'mean_abs_error_reduction_percent', spec='.2f')}")
    for q in result["load_sensitivity"]:
        c = q.get("ci95")
        lines.append(f"rated ÷ no-load mean |err| {q['controller']:<12s} {q['axis']:<5s} "
                     f"{q['rated_over_no_load_mean_abs_error']:.3f}" + (f" [{c[0]:.3f}, {c[1]:.3f}]" if c else ""))
    if result.get("note"):
        lines.append(result["note"])
    return lines
