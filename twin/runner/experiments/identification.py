"""`twin identify`: fit Δr4, Δr5 from identification rows and report its statistics (docs/model.md "Identification")."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ...log.atomic import write_atomic
from ...core.geometry import PAPER_TABLE, TableSpec
from ...core.identify import FitResult, IdentificationData, compensated_model_text, fit
from ..outputs.metrics import fit_summary


#: A fit whose residuals in one layer have a larger RMS than this [mm] does not describe the rows (the largest
#: inclinometer noise a scenario allows, 0.5°, is ~2.4 mm of stroke).
MAX_RESIDUAL_RMS_MM = 5.0


def check_plausible(res: FitResult) -> None:
    """Refuse (ValueError) a fit no table of this design can give: estimates beyond the bounds a controller
    accepts (README "Limits": |Δr| <= 10 mm, |δ̄| <= 5 mm, …) or a layer's RMS residual above MAX_RESIDUAL_RMS_MM;
    either means the rows do not come from this mechanism."""
    from ..inputs.scenario import LIMITS

    for layer in np.unique(res.layer):
        r = res.residual_mm[res.layer == layer]
        rms = float(np.sqrt(np.mean(r**2)))
        if not rms <= MAX_RESIDUAL_RMS_MM:
            raise ValueError(f"the {res.model} model does not fit the {layer} rows (RMS residual {rms:.3g} mm, more "
                             f"than {MAX_RESIDUAL_RMS_MM:g} mm; R² {res.r2.get(str(layer), float('nan')):.3g}): the rows "
                             "do not come from this table (check the columns, their units and the layer)")

    for name, value in zip(res.names, res.beta):
        limit = LIMITS.get(f"controller.{name}")
        if limit is None:
            continue
        bound = max(abs(limit.lo), abs(limit.hi))
        if not abs(value) <= bound:
            raise ValueError(f"the {res.model} fit gives {name} = {value:+.4g}, beyond ±{bound:g} {limit.unit}: "
                             "the rows do not come from this table (check the columns, their units and the layer)")


def run_identify(data: IdentificationData, L4_mm: float, L5_mm: float, extended: bool,
                 out_dir: Path | None = None, mean_radius: bool = False, load: bool = False,
                 table: TableSpec = PAPER_TABLE) -> dict:
    """Fit the plain model (and the extended / mean-radius / load ones when asked) on ``table``'s geometry; write
    JSON (with the table's description under "table": ``commands``/``shadow --identified`` check it), model text,
    plots.

    Rows at several payloads fit one model only with ``load``; otherwise the rows at the smallest payload are
    used (the others would bias a model without compliance), and the result says so.
    """
    all_data = data
    geoms = {"pitch": table.pitch, "roll": table.roll}
    note = None
    if np.ptp(data.payload_kg) > 0 and not load:
        keep = data.payload_kg == data.payload_kg.min()
        note = (f"rows at {len(np.unique(data.payload_kg))} payloads: the fits use the {int(keep.sum())} rows at "
                f"{data.payload_kg.min():g} kg (use --load to fit all with the support compliance)")
        data = IdentificationData(*(getattr(data, k)[keep] for k in ("layer", "target_pitch_rad", "target_roll_rad",
                                    "actual_pitch_rad", "actual_roll_rad", "stroke_mm", "payload_kg")))
    plain = fit(data, L4_mm, L5_mm, model="plain", **geoms)
    check_plausible(plain)
    result = fit_summary(plain)
    result["compensated_model"] = compensated_model_text(plain.beta, L4_mm, L5_mm, **geoms)
    result["L_mm"] = {"L4": L4_mm, "L5": L5_mm}
    result["table"] = table.as_dict()
    fits = [plain]
    if extended:
        ext = fit(data, L4_mm, L5_mm, model="extended", **geoms)
        check_plausible(ext)
        fits.append(ext)
        result["extended"] = fit_summary(ext)
        d_aic = ext.aic - plain.aic
        result["comparison"] = {
            "aic_plain": plain.aic, "aic_extended": ext.aic, "delta_aic": d_aic,
            "preferred": "extended" if d_aic < -2 else "plain",
            "note": ("ΔAIC = AIC_extended − AIC_plain; below −2 the data support the zero offsets. "
                     "A large condition number means Δr and the offsets trade off against each other."),
        }
    if mean_radius:
        rad = fit(data, L4_mm, L5_mm, model="radius", **geoms)
        check_plausible(rad)
        fits.append(rad)
        result["mean_radius"] = fit_summary(rad)
        result["mean_radius"]["aic_vs_plain"] = rad.aic - plain.aic
    if note:
        result["note"] = note
    if load:
        lf = fit(all_data, L4_mm, L5_mm, model="load", **geoms)
        check_plausible(lf)
        fits.append(lf)
        result["load"] = fit_summary(lf)
    if out_dir is not None:
        from ..outputs.figures import residual_png   # here, not at import: matplotlib takes ~0.7 s (twin audit needs none)

        out_dir.mkdir(parents=True, exist_ok=True)
        for f in fits:
            residual_png(out_dir / f"residuals_{f.model}.png", f.layer, None, f.residual_mm,
                         f"identification residuals ({f.model} model)")
        write_atomic(out_dir / "identification.json", json.dumps(result, indent=2))
        write_atomic(out_dir / "compensated_model.txt", "\n".join(result["compensated_model"]) + "\n")
    return result


def human_text(result: dict) -> str:
    lines = ([result["note"]] if result.get("note") else []) + [
        f"rows: {result['n_rows']}",
        f"delta_r4 = {result['delta_r4_mm']:+.5f} mm  (se {result['std_err_mm'][0]:.5f}, 95% CI "
        f"[{result['ci95_mm'][0][0]:+.5f}, {result['ci95_mm'][0][1]:+.5f}])",
        f"delta_r5 = {result['delta_r5_mm']:+.5f} mm  (se {result['std_err_mm'][1]:.5f}, 95% CI "
        f"[{result['ci95_mm'][1][0]:+.5f}, {result['ci95_mm'][1][1]:+.5f}])",
        "SSE [mm^2]: " + ", ".join(f"{k} {v:.5f}" for k, v in result["sse_mm2"].items()),
        "R^2: " + ", ".join(f"{k} {v:.7f}" for k, v in result["r2"].items()),
        "J^T J = " + str(np.round(np.array(result["jtj"]), 4).tolist()),
        f"condition number of J^T J: {result['condition_number']:.4g}",
        "compensated model (mm, rad):",
        *("  " + s for s in result["compensated_model"]),
    ]
    if "mean_radius" in result:
        e = result["mean_radius"]
        lines.append("mean-radius model: " + ", ".join(
            f"{n} = {b:+.5f} (se {s:.5f})" for n, b, s in zip(e["parameters"], e["beta"], e["std_err_mm"]))
            + f"; ΔAIC vs plain {e['aic_vs_plain']:+.2f}")
    if "load" in result:
        e = result["load"]
        lines.append("load model: " + ", ".join(
            f"{n} = {b:+.6g} (se {s:.2g})" for n, b, s in zip(e["parameters"], e["beta"], e["std_err_mm"])))
    if "extended" in result:
        e, c = result["extended"], result["comparison"]
        lines += [
            "extended model (stroke offsets): " + ", ".join(
                f"{n} = {b:+.5f} (se {s:.5f})" for n, b, s in zip(e["parameters"], e["beta"], e["std_err_mm"])),
            f"  condition number {e['condition_number']:.4g}; AIC plain {c['aic_plain']:.2f}, "
            f"extended {c['aic_extended']:.2f}: the data support the {c['preferred']} model",
        ]
    return "\n".join(lines)
