"""report.md, report.json and the PNG figures of a run."""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from ...core.identify import compensated_model_text
from ...log.atomic import write_atomic
from ...log.safetext import json_default
from .claims import audit_scope
from .metrics import PERCENT_MIN_TARGET_DEG, fit_summary, load_sensitivity, reductions, validation_metrics


PERCENT_ERROR_NOTE = (f"percent errors are (actual − target)/target × 100 per axis, over targets with "
                      f"|angle| ≥ {PERCENT_MIN_TARGET_DEG}°; smaller targets count in RMSE and absolute errors only")


def figure_names(payloads_kg) -> list[str]:
    """The figures a campaign writes (``validation_figures``, then the residuals and the design), in order."""
    return ([f"errors_{axis}_{int(p)}kg.png" for p in sorted(set(payloads_kg)) for axis in ("pitch", "roll")]
            + [f"summary_{key}.png" for key in ("mean_abs_error_percent", "rmse_rad")]
            + ["identification_residuals.png", "design.png"])


def _fmt(v, spec=".3f"):
    return "—" if v is None else format(v, spec)


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    """Rows as CSV, written atomically (temp + rename)."""
    if not rows:
        return
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, fh.getvalue())


def design_table(design) -> dict:
    return {"runs": design.runs, "factors": design.factors, "generator": list(design.generator),
            "levels": design.levels.tolist(), "cd2": design.cd2,
            "points_deg": design.scaled(-5.0, 5.0).tolist()}


def validation_figures(out: Path, rows: list[dict], metrics: list[dict]) -> list[str]:
    from .figures import bars_png   # matplotlib only where figures are drawn (twin audit draws none)

    files = []
    payloads = sorted({r["payload_kg"] for r in rows})
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    for payload in payloads:
        for axis in ("pitch", "roll"):
            groups = {}
            labels = None
            for c in controllers:
                sel = [r for r in rows if r["payload_kg"] == payload and r["controller"] == c]
                labels = [str(r["run"]) for r in sel]
                groups[c] = [math.degrees(r[f"{axis}_measured_rad"] - r[f"target_{axis}_rad"]) for r in sel]
            name = f"errors_{axis}_{int(payload)}kg.png"
            bars_png(out / name, labels, groups, "measured − target [deg]",
                     f"{axis} error per design run, payload {payload:g} kg (Fig. 11 style)")
            files.append(name)
    for key, label in (("mean_abs_error_percent", "mean |error| [%]"), ("rmse_rad", "RMSE [mdeg]")):
        labels = [f"{a} {p:g} kg" for p in payloads for a in ("pitch", "roll")]
        groups = {}
        for c in controllers:
            vals = []
            for p in payloads:
                for a in ("pitch", "roll"):
                    m = next(x for x in metrics if x["payload_kg"] == p and x["axis"] == a and x["controller"] == c)
                    v = m[key]
                    vals.append(0.0 if v is None else (math.degrees(v) * 1000 if key == "rmse_rad" else v))
            groups[c] = vals
        name = f"summary_{key}.png"
        bars_png(out / name, labels, groups, label, f"{label} per axis and payload (Fig. 12 style)")
        files.append(name)
    return files


def campaign_report(out: Path, scenario, result: dict, truth: dict, analysis: dict | None = None,
                    partial: str | None = None) -> dict:
    """Write report.json, report.md, CSVs and figures for a campaign; returns the report dict. ``partial``:
    why the report is incomplete (it then carries ``"partial": true`` and the reason)."""
    from .figures import residual_png, scatter_design_png   # matplotlib only where figures are drawn

    fit_ = result["fit"]
    rows = result["rows"]
    metrics = validation_metrics(rows, "measured")
    metrics_true = validation_metrics(rows, "true")
    reds = reductions(metrics)
    ident = fit_summary(fit_)
    ident["compensated_model"] = compensated_model_text(fit_.beta, scenario.plant["L4_mm"], scenario.plant["L5_mm"])
    report = {
        **({"partial": True, "partial_reason": partial} if partial else {}),
        "scenario": scenario.as_dict(),
        "identified": {"delta_r4_mm": float(fit_.beta[0]), "delta_r5_mm": float(fit_.beta[1]),
                       "std_err_mm": fit_.std_err.tolist(), "ci95_mm": fit_.ci95().tolist(), "fit": ident},
        "truth": truth,
        "truth_within_ci95": [bool(lo <= t <= hi) for (lo, hi), t in
                              zip(fit_.ci95(), (truth["delta_r4_mm"], truth["delta_r5_mm"]))],
        "validation": metrics,
        "validation_true_pose": metrics_true,
        "reductions": reds,
        "design": design_table(result["design"]),
        "percent_error_note": PERCENT_ERROR_NOTE,
    }
    paper = result.get("fit_paper")
    if paper is not None:
        report["identified_paper_model"] = {**fit_summary(paper), "truth_within_ci95": [
            bool(lo <= t <= hi) for (lo, hi), t in zip(paper.ci95(), (truth["delta_r4_mm"], truth["delta_r5_mm"]))]}
    if result.get("fit_load") is not None:
        lf = result["fit_load"]
        report["identified_load_model"] = fit_summary(lf)
    report["load_sensitivity"] = load_sensitivity(metrics)
    if result.get("fit_extended") is not None:
        report["identified_extended"] = fit_summary(result["fit_extended"])
    if analysis is not None:
        report["analysis"] = {k: analysis[k] for k in ("pitch", "roll", "monte_carlo")}
    figs = validation_figures(out, rows, metrics)
    residual_png(out / "identification_residuals.png", fit_.layer, None, fit_.residual_mm,
                 "identification residuals on the twin")
    scatter_design_png(out / "design.png", result["design"].scaled(-5.0, 5.0),
                       f"U{result['design'].runs}({result['design'].runs}²), CD2 = {result['design'].cd2:.5f}")
    figs += ["identification_residuals.png", "design.png"]
    report["figures"] = figs
    report["audit_scope"] = audit_scope(report, partial=bool(partial))
    write_rows_csv(out / "validation.csv", rows)
    write_atomic(out / "report.json", json.dumps(report, indent=2, default=json_default))
    write_atomic(out / "report.md", campaign_markdown(report))
    return report


def campaign_markdown(r: dict) -> str:
    ident, truth = r["identified"], r["truth"]
    lines = [f"# Campaign report: {r['scenario']['name']}", "",
             *([f"**Partial report**: {r['partial_reason']}.", ""] if r.get("partial") else []),
             "## Identification (on the twin, no load, linear baseline controller)", "",
             "Model: M7 with the layers' mean contour errors δ̄ free (unbiased for any δ1, δ2; the paper's M7 "
             "fixes δ̄ = Δr/2, i.e. δ1 = 0). The paper's plain fit is in report.json, `identified_paper_model`.", "",
             "| parameter | identified [mm] | std. error [mm] | 95 % CI [mm] | plant truth [mm] | truth in CI |",
             "|---|---|---|---|---|---|"]
    for i, name in enumerate(("Δr4", "Δr5")):
        lo, hi = ident["ci95_mm"][i]
        t = truth["delta_r4_mm" if i == 0 else "delta_r5_mm"]
        lines.append(f"| {name} | {ident['delta_r4_mm' if i == 0 else 'delta_r5_mm']:+.5f} | "
                     f"{ident['std_err_mm'][i]:.5f} | [{lo:+.5f}, {hi:+.5f}] | {t:+.5f} | "
                     f"{'yes' if r['truth_within_ci95'][i] else 'NO'} |")
    f = ident["fit"]
    if len(f["beta"]) > 2:
        lines += ["", "Mean contour errors: " + ", ".join(
            f"{n} = {b:+.4f} ± {e:.4f} mm" for n, b, e in zip(f["parameters"][2:], f["beta"][2:], f["std_err_mm"][2:]))]
    pm = r.get("identified_paper_model")
    if pm:
        lines += ["", f"Paper's model (δ̄ = Δr/2): Δr4 = {pm['delta_r4_mm']:+.5f} ± {pm['std_err_mm'][0]:.5f}, "
                      f"Δr5 = {pm['delta_r5_mm']:+.5f} ± {pm['std_err_mm'][1]:.5f} mm; truth in its CI: "
                      f"{pm['truth_within_ci95']}"]
    lines += ["", f"SSE [mm²]: pitch {f['sse_mm2'].get('pitch', float('nan')):.6f}, roll "
                  f"{f['sse_mm2'].get('roll', float('nan')):.6f}; R²: "
                  + ", ".join(f"{k} {v:.7f}" for k, v in f["r2"].items())
              + f"; cond(JᵀJ) = {f['condition_number']:.4g}", "", "Compensated model:", "", "```",
              *f["compensated_model"], "```", "",
              "## Validation (uniform design, inclinometer readings)", "", r["percent_error_note"] + ".", "",
              "| payload [kg] | controller | axis | mean error [%] | mean abs error [%] | max abs error [%] | "
              "RMSE [deg] |", "|---|---|---|---|---|---|---|"]
    for m in r["validation"]:
        lines.append(f"| {m['payload_kg']:g} | {m['controller']} | {m['axis']} | {_fmt(m['mean_error_percent'])} | "
                     f"{_fmt(m['mean_abs_error_percent'])} | {_fmt(m['max_abs_error_percent'])} | "
                     f"{math.degrees(m['rmse_rad']):.5f} |")
    if r.get("load_sensitivity"):
        lines += ["", "## Rated load ÷ no load (mean absolute error)", "", "| controller | axis | ratio |", "|---|---|---|"]
        for d in r["load_sensitivity"]:
            lines.append(f"| {d['controller']} | {d['axis']} | {d['rated_over_no_load_mean_abs_error']:.2f} |")
    if r.get("identified_load_model"):
        lm = r["identified_load_model"]
        lines += ["", "Load model (identification at no load and rated load): " + ", ".join(
            f"{n} = {b:+.6g} ± {e:.2g}" for n, b, e in zip(lm["parameters"], lm["beta"], lm["std_err_mm"]))]
    lines += ["", "## Reductions against the linear baseline", "",
              "| payload [kg] | controller | axis | mean abs error reduction [%] | RMSE reduction [%] |",
              "|---|---|---|---|---|"]
    for d in r["reductions"]:
        lines.append(f"| {d['payload_kg']:g} | {d['controller']} | {d['axis']} | "
                     f"{_fmt(d['mean_abs_error_reduction_percent'], '.2f')} | {_fmt(d['rmse_reduction_percent'], '.2f')} |")
    des = r["design"]
    lines += ["", f"## Uniform design U{des['runs']}({des['runs']}²)", "",
              f"Good lattice points, generator {des['generator']}, centred L2 discrepancy {des['cd2']:.6f}.", "",
              "| run | levels | pitch [deg] | roll [deg] |", "|---|---|---|---|"]
    for i, (lv, pt) in enumerate(zip(des["levels"], des["points_deg"]), start=1):
        lines.append(f"| {i} | {lv} | {pt[0]:+.3f} | {pt[1]:+.3f} |")
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in r["figures"]]
    if "analysis" in r:
        lines += ["", "Heat maps of the numerical analysis: `analysis/`."]
    return "\n".join(lines) + "\n"
