import json

import numpy as np
import pytest
from scipy.stats import qmc

from twin.core.design import glp_levels, uniform_design

from conftest import run_twin


def test_glp_minimises_cd_over_all_generators():
    d = uniform_design(13, 2)
    for h in range(2, 13):
        lv = glp_levels(13, (1, h))
        assert qmc.discrepancy((2 * lv - 1) / 26.0, method="CD") >= d.cd2 - 1e-12
    # each column is a permutation of 1..n (a U-type design)
    for j in range(2):
        assert sorted(d.levels[:, j]) == list(range(1, 14))


def test_design_three_factors():
    d = uniform_design(11, 3)
    assert d.levels.shape == (11, 3) and len(set(d.generator)) == 3


def test_design_impossible():
    with pytest.raises(ValueError, match="coprime"):
        uniform_design(6, 4)


def test_cli_design_json():
    out = json.loads(run_twin("design", "--runs", "13", "--json", check_code=0).stdout)
    assert out["runs"] == 13 and out["factors"] == 2
    pts = np.array(out["points"])
    assert pts.shape == (13, 2) and np.all(np.abs(pts) <= 5.0)
    assert out["cd2"] == pytest.approx(qmc.discrepancy((2 * np.array(out["levels"]) - 1) / 26, method="CD"))


def test_cli_analyze_json(tmp_path):
    out = json.loads(run_twin("analyze", "--json", "--out", tmp_path, "--mc-tables", "200", check_code=0).stdout)
    for layer in ("pitch", "roll"):
        r = out[layer]
        assert {"slope_deg_per_mm", "intercept_deg", "inverse_slope_mm_per_deg", "inverse_intercept_mm",
                "r2"} <= set(r["linear_fit"])
        assert {"extreme_percent", "extreme_deviation_percent"} <= set(r["independent_error"])
        assert {"extreme_percent", "extreme_deviation_percent", "delta_r_range_mm"} <= set(r["coupling_error"])
        assert len(r["volatility"]) == 6 and {"delta_mm", "mu_percent", "sigma_percent"} <= set(r["volatility"][0])
        assert r["tolerance_mm"] > 0 and "theta_m_rad" in r and "grid" in r
    assert (tmp_path / "heatmap_independent_pitch.png").exists()
    assert (tmp_path / "analysis.json").exists()
    assert out["monte_carlo"]["classes"][0]["n_tables"] == 200


def test_cli_bad_usage_exit_2():
    assert run_twin("design", "--runs", "x").returncode == 2
    assert run_twin("design", "--runs", "1").returncode == 2
