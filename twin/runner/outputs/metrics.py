"""The metrics of a run's rows and fits, as ``report.json`` states them (and ``twin audit`` and ``twin validate``
recompute them): per-axis errors, reductions against a baseline controller, rated ÷ no-load ratios, the
identified values of a fit. Pure functions of rows and fit results; no files."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ...core.identify import FitResult

#: Percent errors are undefined for |target| below this [deg] (docs/model.md "Experiments").
PERCENT_MIN_TARGET_DEG = 0.5


def axis_metrics(target_rad, actual_rad) -> dict:
    """Errors of one axis: percent statistics over |target| ≥ 0.5°, absolute ones over all points."""
    t = np.asarray(target_rad, dtype=float)
    a = np.asarray(actual_rad, dtype=float)
    err = a - t
    use = np.abs(np.degrees(t)) >= PERCENT_MIN_TARGET_DEG
    pct = err[use] / t[use] * 100.0
    out = {
        "n_points": int(t.size),
        "n_percent_points": int(use.sum()),
        "mean_error_percent": float(np.mean(pct)) if pct.size else None,
        "mean_abs_error_percent": float(np.mean(np.abs(pct))) if pct.size else None,
        "max_abs_error_percent": float(np.max(np.abs(pct))) if pct.size else None,
        "max_error_percent_signed": float(pct[np.argmax(np.abs(pct))]) if pct.size else None,
        "rmse_rad": float(np.sqrt(np.mean(err**2))),
        "mean_abs_error_rad": float(np.mean(np.abs(err))),
        "max_abs_error_rad": float(np.max(np.abs(err))),
    }
    return out


def validation_metrics(rows: list[dict], use: str = "measured") -> list[dict]:
    """One entry per (payload, controller, axis); ``use`` = "measured" (inclinometer) or "true" (plant truth)."""
    out = []
    keys = sorted({(r["payload_kg"], r["controller"]) for r in rows}, key=lambda k: (k[0], k[1]))
    order = {c: i for i, c in enumerate(dict.fromkeys(r["controller"] for r in rows))}
    keys.sort(key=lambda k: (k[0], order[k[1]]))
    for payload, controller in keys:
        sel = [r for r in rows if r["payload_kg"] == payload and r["controller"] == controller]
        for axis in ("pitch", "roll"):
            col = f"{axis}_measured_rad" if use == "measured" else f"{axis}_rad"
            m = axis_metrics([r[f"target_{axis}_rad"] for r in sel], [r[col] for r in sel])
            out.append({"payload_kg": payload, "controller": controller, "axis": axis, **m})
    return out


def reductions(metrics: list[dict], baseline: str = "linear") -> list[dict]:
    """Reduction of mean absolute error and RMSE of every controller against the baseline, per payload/axis."""
    out = []
    base = {(m["payload_kg"], m["axis"]): m for m in metrics if m["controller"] == baseline}
    for m in metrics:
        if m["controller"] == baseline or (m["payload_kg"], m["axis"]) not in base:
            continue
        b = base[(m["payload_kg"], m["axis"])]

        def red(key):
            if b[key] in (None, 0) or m[key] is None:
                return None
            return float((1.0 - m[key] / b[key]) * 100.0)

        out.append({"payload_kg": m["payload_kg"], "axis": m["axis"], "controller": m["controller"],
                    "baseline": baseline,
                    "mean_abs_error_reduction_percent": red("mean_abs_error_percent"),
                    "mean_abs_error_rad_reduction_percent": red("mean_abs_error_rad"),
                    "rmse_reduction_percent": red("rmse_rad")})
    return out


def load_sensitivity(metrics: list[dict]) -> list[dict]:
    """Per controller and axis: mean absolute error [%] at the largest payload ÷ at no load."""
    out = []
    payloads = sorted({m["payload_kg"] for m in metrics})
    if len(payloads) < 2 or payloads[0] != 0:
        return out
    for c in dict.fromkeys(m["controller"] for m in metrics):
        for axis in ("pitch", "roll"):
            lo = next(m for m in metrics if m["controller"] == c and m["axis"] == axis and m["payload_kg"] == 0)
            hi = next(m for m in metrics if m["controller"] == c and m["axis"] == axis and m["payload_kg"] == payloads[-1])
            if lo["mean_abs_error_percent"] and hi["mean_abs_error_percent"] is not None:
                out.append({"controller": c, "axis": axis, "payload_kg": payloads[-1],
                            "rated_over_no_load_mean_abs_error": hi["mean_abs_error_percent"] / lo["mean_abs_error_percent"]})
    return out


def fit_summary(res: FitResult) -> dict:
    """A fit as ``report.json`` and ``identification.json`` state it: ``model``, ``parameters`` (names) and
    ``beta``, ``delta_r4_mm``, ``delta_r5_mm`` [mm], ``std_err_mm``, ``ci95_mm`` (95 % intervals) [mm], ``sse_mm2``
    and ``r2`` per layer, the shapes of the Jacobian and sensitivity matrices, ``jtj``, ``condition_number``,
    ``sigma_mm`` [mm], ``aic``, ``n_rows``, and the fit's extras (``FitResult.extra``)."""
    ci = res.ci95()
    out = {
        "model": res.model,
        "parameters": res.names,
        "beta": res.beta.tolist(),
        "delta_r4_mm": float(res.beta[0]),
        "delta_r5_mm": float(res.beta[1]),
        "std_err_mm": res.std_err.tolist(),
        "ci95_mm": ci.tolist(),
        "sse_mm2": res.sse_mm2,
        "r2": res.r2,
        "jacobian_shape": list(res.jacobian.shape),
        "jtj": res.jtj.tolist(),
        "sensitivity_shape": list(res.sensitivity.shape),
        "condition_number": res.condition_number,
        "sigma_mm": float(np.sqrt(res.sigma2_mm2)),
        "aic": res.aic,
        "n_rows": res.n_rows,
    }
    out.update(res.extra)
    return out
