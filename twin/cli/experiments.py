"""``twin analyze``, ``twin identify`` and ``twin design``: the numerical analysis, the fit of Δr4, Δr5, and the
uniform design (the work is in ``twin.runner.experiments`` and ``twin.core``)."""
from __future__ import annotations

from pathlib import Path

from .options import EXIT_OK, BadInput, bounded, print_json, table_option, table_or_default


def cmd_analyze(args) -> int:
    from ..runner.experiments.analyze import AnalysisSettings, run_analysis

    try:
        settings = AnalysisSettings(stroke_step_mm=args.stroke_step, bound_percent=args.bound,
                                    mc_tables=args.mc_tables, seed=args.seed)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    table = table_or_default(args)
    out = Path(args.out)
    result = run_analysis(settings, out, table)
    if args.json:
        print_json(result)
    else:
        for name in ("pitch", "roll"):
            r = result[name]
            lf = r["linear_fit"]
            print(f"{name}: theta_m = {r['theta_m_over_pi']:.5f} pi rad; linear model x[deg] = "
                  f"{lf['slope_deg_per_mm']:.5f} s {lf['intercept_deg']:+.4f} (R^2 {lf['r2']:.7f}); inverse s = "
                  f"{lf['inverse_slope_mm_per_deg']:.4f} x[deg] + {lf['inverse_intercept_mm']:.4f}")
            ie, ce = r["independent_error"], r["coupling_error"]
            print(f"  independent error E: extreme {ie['extreme_percent']:.3f} %, extreme deviation "
                  f"{ie['extreme_deviation_percent']:.3f} %; coupling error: extreme {ce['extreme_percent']:.3f} %, "
                  f"deviation {ce['extreme_deviation_percent']:.3f} % over Δr in {ce['delta_r_range_mm']} mm")
            print("  volatility: " + "; ".join(f"δ={v['delta_mm']:+.2f}: μ {v['mu_percent']:+.4f} % σ "
                                               f"{v['sigma_percent']:.4f}" for v in r["volatility"]))
            print(f"  tolerance for |E| <= {r['bound_percent']} %: ±{r['tolerance_mm']:.4f} mm")
        for c in result["monte_carlo"]["classes"]:
            print(f"Monte Carlo ±{c['tolerance_mm']} mm: yield {c['yield'] * 100:.1f} % of {c['n_tables']} tables "
                  f"within {c['spec_deg']} deg; worst roll p95 {c['max_abs_roll_error_deg']['p95']:.4f} deg")
        print(f"wrote {out}/analysis.json and heat maps")
    return EXIT_OK


def cmd_identify(args) -> int:
    from ..runner.experiments.identification import human_text, run_identify
    from ..runner.logtools.logdata import load_identification

    data, table = load_identification(Path(args.data), table_option(args))
    L4 = table.pitch.L_mm if args.L4 is None else args.L4
    L5 = table.roll.L_mm if args.L5 is None else args.L5
    try:
        result = run_identify(data, L4, L5, args.extended, Path(args.out) if args.out else None,
                              mean_radius=args.mean_radius, load=args.load, table=table)
    except ValueError as exc:
        raise BadInput(f"{args.data}: {exc}") from None
    if args.json:
        print_json(result)
    else:
        print(human_text(result))
        if args.out:
            print(f"wrote {args.out}/identification.json, compensated_model.txt and residual plots")
    return EXIT_OK


def cmd_design(args) -> int:
    from ..core.design import uniform_design
    from ..core.geometry import ANGLE_LIMIT_RAD
    import numpy as np

    from ..core.design import search_work
    from ..runner.inputs.scenario import MAX_DESIGN_WORK

    work = search_work(args.runs, args.factors)
    if work > MAX_DESIGN_WORK:
        raise BadInput(f"U_{args.runs}({args.runs}^{args.factors}): the generator search would take {work:.3g} "
                       f"operations (candidates × runs² × factors), at most {MAX_DESIGN_WORK:g}; use fewer runs "
                       f"or factors")
    try:
        d = uniform_design(args.runs, args.factors)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    lim = float(np.degrees(ANGLE_LIMIT_RAD))
    points = d.scaled(-lim, lim)
    if args.json:
        print_json({"runs": d.runs, "factors": d.factors, "generator": list(d.generator),
                     "levels": d.levels.tolist(), "points": points.tolist(), "cd2": d.cd2})
        return EXIT_OK
    print(f"U_{d.runs}({d.runs}^{d.factors}) good lattice points, generator {d.generator}, CD2 = {d.cd2:.6f}")
    head = "run | " + " ".join(f"u{j + 1:<3}" for j in range(d.factors)) + " | targets over ±5 deg"
    print(head)
    for i in range(d.runs):
        print(f"{i + 1:3d} | " + " ".join(f"{u:<4d}" for u in d.levels[i]) + " | " +
              " ".join(f"{p:+7.3f}" for p in points[i]))
    return EXIT_OK



def add_parsers(sub) -> None:
    """``twin analyze``, ``twin identify``, ``twin design``."""
    from ..core.geometry import PITCH, ROLL

    a = sub.add_parser("analyze", help="numerical analysis: heat maps, volatility, tolerance, Monte Carlo")
    a.add_argument("--out", default="logs/analysis", help="output folder (default logs/analysis)")
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.add_argument("--stroke-step", type=bounded("analyze --stroke-step"), default=1.0, help="stroke grid step [mm] (default 1)")
    a.add_argument("--bound", type=bounded("analyze --bound"), default=0.26, help="|E| bound for the tolerance design [%%]")
    a.add_argument("--mc-tables", type=bounded("analyze --mc-tables", int), default=2000, help="Monte Carlo tables per tolerance class")
    a.add_argument("--seed", type=bounded("analyze --seed", int), default=0)
    a.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml)")
    a.set_defaults(func=cmd_analyze)

    i = sub.add_parser("identify", help="fit Δr4, Δr5 from identification data (CSV or a run's MCAP log)")
    i.add_argument("data")
    i.add_argument("--json", action="store_true")
    i.add_argument("--extended", action="store_true", help="also fit the zero-offset model and compare by AIC")
    i.add_argument("--mean-radius", action="store_true",
                   help="also fit the mean contour error of each layer (M7 assumes δ1 = 0)")
    i.add_argument("--load", action="store_true",
                   help="also fit the support compliance (needs a payload_kg column with two or more payloads)")
    i.add_argument("--out", default=None, help="write identification.json, the model and residual plots here")
    i.add_argument("--L4", type=bounded("identify --L4"), default=None,
                   help=f"pitch groove spacing [mm] (default the table's L_mm, {PITCH.L_mm:g} for the paper's)")
    i.add_argument("--L5", type=bounded("identify --L5"), default=None,
                   help=f"roll groove spacing [mm] (default the table's L_mm, {ROLL.L_mm:g} for the paper's)")
    i.add_argument("--table", metavar="FILE", help="table description file (default tables/paper.toml; for a "
                                                   "run's .mcap the log's own table)")
    i.set_defaults(func=cmd_identify)

    d = sub.add_parser("design", help="uniform design U_N(N^K) by good lattice points")
    d.add_argument("--runs", type=bounded("design --runs", int), default=13)
    d.add_argument("--factors", type=bounded("design --factors", int), default=2)
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_design)
