"""`twin analyze`: the numerical analysis (docs/model.md "Numerical analysis") with its figures and ``analysis.json``."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...log.atomic import write_atomic
from ...core import analysis
from ...core.geometry import PAPER_TABLE, TableSpec
from ...core.kinematics import linear_fit, theta_m_rad

VOLATILITY_DELTAS_MM = (-0.03, -0.02, -0.01, 0.01, 0.02, 0.03)


@dataclass
class AnalysisSettings:
    stroke_step_mm: float = 1.0
    delta_min_mm: float = -0.5
    delta_max_mm: float = 0.5
    delta_points: int = 101
    delta_r_min_mm: float = -0.5
    delta_r_max_mm: float = 0.5
    bound_percent: float = 0.26
    mc_tolerances_mm: tuple = (0.01, 0.03, 0.1)
    mc_tables: int = 2000
    mc_spec_deg: float = 0.02
    seed: int = 0

    def __post_init__(self):
        if self.delta_points < 2:
            raise ValueError(f"delta_points must be >= 2, got {self.delta_points}")
        if not self.delta_min_mm < self.delta_max_mm or not self.delta_r_min_mm < self.delta_r_max_mm:
            raise ValueError("each error range needs min < max")
        if self.mc_tables < 1:
            raise ValueError(f"mc_tables must be >= 1, got {self.mc_tables}")


def run_analysis(settings: AnalysisSettings, out_dir: Path | None = None, table: TableSpec = PAPER_TABLE) -> dict:
    """Compute everything for ``table``; write PNGs and analysis.json into ``out_dir`` when given. Returns the JSON
    dict (for a table other than the default one, with its description under "table")."""
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    deltas = np.linspace(settings.delta_min_mm, settings.delta_max_mm, settings.delta_points)
    delta_rs = np.linspace(settings.delta_r_min_mm, settings.delta_r_max_mm, settings.delta_points)
    result: dict = {"settings": {k: v for k, v in settings.__dict__.items()}}
    result["settings"]["mc_tolerances_mm"] = list(settings.mc_tolerances_mm)
    if table != PAPER_TABLE:
        result["table"] = table.as_dict()
    for name, geom in table.layers.items():
        strokes = analysis.stroke_grid_mm(geom, settings.stroke_step_mm, exclude_s_m=True)
        indep = analysis.independent_heat_map(geom, strokes, deltas)
        coup = analysis.coupling_heat_map(geom, strokes, delta_rs, geom.L_mm)
        result[name] = {
            "theta_m_rad": theta_m_rad(geom),
            "theta_m_over_pi": theta_m_rad(geom) / np.pi,
            "linear_fit": linear_fit(geom).as_dict(),
            "independent_error": {"extreme_percent": indep.extreme_percent,
                                  "extreme_deviation_percent": indep.extreme_deviation_percent,
                                  "delta_range_mm": [settings.delta_min_mm, settings.delta_max_mm]},
            "volatility": analysis.volatility(geom, strokes, VOLATILITY_DELTAS_MM),
            "tolerance_mm": analysis.tolerance_mm(geom, strokes, settings.bound_percent),
            "coupling_error": {"extreme_percent": coup.extreme_percent,
                               "extreme_deviation_percent": coup.extreme_deviation_percent,
                               "delta_r_range_mm": [settings.delta_r_min_mm, settings.delta_r_max_mm],
                               "L_mm": geom.L_mm},
            "grid": {"stroke_min_mm": float(strokes[0]), "stroke_max_mm": float(strokes[-1]),
                     "stroke_step_mm": settings.stroke_step_mm, "n_strokes": int(strokes.size),
                     "excluded_stroke_mm": geom.s_m_mm, "n_params": int(deltas.size)},
            "bound_percent": settings.bound_percent,
        }
        if out_dir is not None:
            from ..outputs.figures import heat_map_png   # matplotlib only where figures are drawn (twin audit draws none)

            heat_map_png(out_dir / f"heatmap_independent_{name}.png", strokes, deltas, indep.values_percent,
                         f"{name}: independent error E [%]", "contour error δ [mm]")
            heat_map_png(out_dir / f"heatmap_coupling_{name}.png", strokes, delta_rs, coup.values_percent,
                         f"{name}: coupling error ε [%]", "side difference Δr [mm]")
    mc = analysis.monte_carlo_tolerance(settings.mc_tolerances_mm, settings.mc_tables, settings.mc_spec_deg,
                                        settings.seed, pitch=table.pitch, roll=table.roll, base=table.plant_params(),
                                        limit_rad=table.angle_limit_rad)
    result["monte_carlo"] = {
        "method": "δ per side ~ U(-t, t); nominal inverse kinematics; 11x11 target grid over "
                  f"±{table.angle_limit_deg:g} deg; no load",
        "classes": [c.summary() for c in mc],
    }
    if out_dir is not None:
        write_atomic(out_dir / "analysis.json", json.dumps(result, indent=2))
    return result
