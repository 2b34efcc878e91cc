"""The independent-error heat map: the precise closed form, the verified Chebyshev path and its fallback.

References are computed with mpmath at 50 digits from M4/M9 as written (arccos of the triangle), so they do
not share any rearrangement with the code under test.
"""
import mpmath as mp
import numpy as np
import pytest

from twin.core import analysis as a
from twin.core.errors import independent_error_percent, independent_error_precise_percent
from twin.core.geometry import PITCH, ROLL, LayerGeometry

mp.mp.dps = 50

# a layer whose stroke range ends next to the triangle's limit s = r + m, where E stops being smooth in δ
EDGE = LayerGeometry("edge", r_mm=280.0, m_mm=320.0, s_m_mm=500.0, s_max_mm=599.6, s_min_mm=400.0,
                     l_mm=1000.0, L_mm=100.0)


def reference_percent(geom: LayerGeometry, stroke_mm: float, delta_mm: float) -> float:
    r, m, s, d = (mp.mpf(float(v)) for v in (geom.r_mm, geom.m_mm, stroke_mm, delta_mm))
    s_m = mp.mpf(geom.s_m_mm)
    theta_m = mp.acos((r * r + m * m - s_m * s_m) / (2 * r * m))
    x = mp.acos((r * r + m * m - s * s) / (2 * r * m)) - theta_m
    x_err = mp.acos(((r + d) ** 2 + m * m - s * s) / (2 * (r + d) * m)) - theta_m
    return float((x_err - x) / x * 100)


def test_precise_form_matches_50_digits_where_m9_loses_digits():
    rng = np.random.default_rng(7)
    worst_precise = worst_m9 = 0.0
    for geom in (PITCH, ROLL):
        strokes = np.concatenate([rng.uniform(geom.s_min_mm, geom.s_max_mm, 12),
                                  geom.s_m_mm + np.array([1e-3, -1e-2, 0.3])])
        for s in strokes:
            for d in (0.5, -0.5, 1e-6, -0.013, 3.0, -5.0):
                ref = reference_percent(geom, s, d)
                worst_precise = max(worst_precise, abs(independent_error_precise_percent(s, d, geom) / ref - 1))
                worst_m9 = max(worst_m9, abs(independent_error_percent(s, d, geom) / ref - 1))
    assert worst_precise < 1e-12
    assert worst_m9 > 1e-7          # why the interpolant's nodes use the precise form, not M9


def test_precise_form_broadcasts_and_refuses_what_m9_refuses():
    s = a.stroke_grid_mm(PITCH, 5.0)
    d = np.array([-0.2, 0.0, 0.4])
    grid = independent_error_precise_percent(s[None, :], d[:, None], PITCH)
    assert grid.shape == (3, s.size) and np.all(grid[1] == 0.0)
    assert isinstance(independent_error_precise_percent(170.0, 0.1, PITCH), float)
    with pytest.raises(ValueError, match="exclude the stroke s_m"):
        independent_error_precise_percent(PITCH.s_m_mm, 0.1, PITCH)
    with pytest.raises(ValueError, match="outside the mechanism"):
        independent_error_precise_percent(599.6, -41.0, EDGE)


@pytest.mark.parametrize("geom, lo, hi, rows", [(PITCH, -0.5, 0.5, 301), (ROLL, -0.5, 0.5, 120),
                                                (PITCH, -5.0, 5.0, 200), (ROLL, 0.1, 0.2, 64),
                                                (EDGE, -0.3, 0.3, 90)])
def test_interpolated_grid_equals_the_exact_values(geom, lo, hi, rows):
    s = a.stroke_grid_mm(geom, 0.7)
    d = np.linspace(lo, hi, rows)
    assert a._chebyshev_grid(geom, s, d) is not None, "expected the interpolated path on this grid"
    hm = a.independent_heat_map(geom, s, d).values_percent
    exact = independent_error_precise_percent(s[None, :], d[:, None], geom)
    column = np.max(np.abs(exact), axis=0)
    assert np.max(np.abs(hm - exact) / column) < 1e-12
    # and equal to M9 point by point to M9's own rounding
    np.testing.assert_allclose(hm, independent_error_percent(s[None, :], d[:, None], geom), rtol=1e-7, atol=1e-8)
    rng = np.random.default_rng(rows)
    for i, j in zip(rng.integers(0, d.size, 15), rng.integers(0, s.size, 15)):
        assert abs(hm[i, j] - reference_percent(geom, s[j], d[i])) <= 1e-12 * column[j]


def test_near_the_triangle_limit_the_interpolant_is_refused_and_m9_is_used():
    s = np.linspace(590.0, 599.6, 150)
    d = np.linspace(-0.39, 0.3, 100)          # r' + m = 599.61: arccos's square-root end inside the range
    assert a._chebyshev_grid(EDGE, s, d) is None
    hm = a.independent_heat_map(EDGE, s, d).values_percent
    np.testing.assert_array_equal(hm, a.independent_heat_map(EDGE, s, d, method="direct").values_percent)
    for i, j in ((0, 149), (50, 0), (99, 75)):
        assert hm[i, j] == pytest.approx(reference_percent(EDGE, s[j], d[i]), rel=1e-9)


def test_direct_method_small_grids_and_row_order():
    s = a.stroke_grid_mm(ROLL, 1.0)
    d = np.linspace(-0.5, 0.5, 100)
    direct = a.independent_heat_map(ROLL, s, d, method="direct").values_percent
    np.testing.assert_allclose(direct, independent_error_percent(s[None, :], d[:, None], ROLL),
                               rtol=1e-9, atol=1e-12)
    # a shuffled δ axis with repeats gives the same values row for row
    order = np.random.default_rng(3).permutation(np.concatenate([np.arange(100), np.arange(0, 100, 7)]))
    auto = a.independent_heat_map(ROLL, s, d).values_percent
    np.testing.assert_allclose(a.independent_heat_map(ROLL, s, d[order]).values_percent, auto[order],
                               rtol=0, atol=1e-12 * np.max(np.abs(auto)))
    with pytest.raises(ValueError, match="method"):
        a.independent_heat_map(ROLL, s, d, method="chebyshev")


def test_grid_outside_the_mechanism_names_the_stroke_on_both_paths():
    s = np.linspace(590.0, 599.6, 80)
    for rows in (10, 100):
        with pytest.raises(ValueError, match="outside the mechanism"):
            a.independent_heat_map(EDGE, s, np.linspace(-0.5, 0.3, rows))
