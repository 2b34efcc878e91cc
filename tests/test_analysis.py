import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from twin.core import analysis as a
from twin.core.errors import coupling_error_percent, independent_error_percent
from twin.core.geometry import PITCH, ROLL, PlantParams
from twin.core.kinematics import forward_rad, inverse_mm
from twin.core.plant import pose_rad


def test_stroke_grid_excludes_s_m():
    g = a.stroke_grid_mm(PITCH)
    assert PITCH.s_m_mm not in g
    assert g[0] >= PITCH.s_min_mm and g[-1] <= PITCH.s_max_mm
    assert np.allclose(np.diff(g[g < 180]), 1.0)


def test_independent_error_by_hand():
    s, d = 190.0, 0.2
    x = forward_rad(s, PITCH)
    xe = forward_rad(s, PITCH, d)
    assert independent_error_percent(s, d, PITCH) == pytest.approx((xe - x) / x * 100)


def test_independent_error_singular_point_refused():
    with pytest.raises(ValueError, match="undefined"):
        independent_error_percent(PITCH.s_m_mm, 0.1, PITCH)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.001, 0.5), st.sampled_from([PITCH, ROLL]))
def test_E_nearly_antisymmetric_in_delta(d, geom):
    s = a.stroke_grid_mm(geom)
    ep = independent_error_percent(s, d, geom)
    em = independent_error_percent(s, -d, geom)
    # antisymmetric to first order in δ: the even part is O(δ²), so relative to the odd part it is O(δ)
    assert np.max(np.abs(ep + em)) <= 0.1 * d * np.max(np.abs(ep - em))


def test_coupling_error_by_hand():
    x, dr, L = 0.05, -0.25, 132.4
    assert coupling_error_percent(x, dr, L) == pytest.approx(np.arctan(dr * np.cos(x) / L) / x * 100)


def test_heat_map_shapes_and_extremes():
    s = a.stroke_grid_mm(PITCH)
    d = np.linspace(-0.5, 0.5, 11)
    hm = a.independent_heat_map(PITCH, s, d)
    assert hm.values_percent.shape == (11, s.size)
    # symmetric range: extreme deviation is about twice the extreme
    assert hm.extreme_deviation_percent == pytest.approx(2 * hm.extreme_percent, rel=0.05)
    # the in-place grid equals the checked broadcast computation and a loop reference for one cell
    np.testing.assert_allclose(hm.values_percent, independent_error_percent(s[None, :], d[:, None], PITCH),
                               rtol=1e-9, atol=1e-12)
    j = 3
    assert hm.values_percent[2, j] == pytest.approx(independent_error_percent(s[j], d[2], PITCH))


def test_volatility_population_std():
    s = a.stroke_grid_mm(ROLL)
    v = a.volatility(ROLL, s, [0.02])[0]
    e = independent_error_percent(s, 0.02, ROLL)
    assert v["mu_percent"] == pytest.approx(e.mean())
    assert v["sigma_percent"] == pytest.approx(np.sqrt(np.mean((e - e.mean()) ** 2)))


def test_tolerance_design_meets_bound_and_is_tight():
    s = a.stroke_grid_mm(PITCH)
    t = a.tolerance_mm(PITCH, s, 0.26)
    for sign in (1, -1):
        assert np.max(np.abs(independent_error_percent(s, sign * t, PITCH))) <= 0.26 + 1e-9
    assert max(np.max(np.abs(independent_error_percent(s, sg * t * 1.01, PITCH))) for sg in (1, -1)) > 0.26
    assert t == pytest.approx(0.03, abs=0.005)   # the paper's ±0.03 mm class


def test_plant_pose_inverts_compensated_ik():
    from twin.core.kinematics import compensated_inverse_mm

    p = PlantParams()
    x4, y5 = np.radians(3.0), np.radians(-2.0)
    s4, s5 = compensated_inverse_mm(x4, y5, p.delta_r4_mm, p.delta_r5_mm, p.L4_mm, p.L5_mm)
    pitch, roll = pose_rad(s4, s4, s5, s5, p)
    # docs/model.md "Plant": cancels up to the Δr²/4 term, about 1e-4 mm of stroke (~2e-5 deg)
    assert abs(np.degrees(pitch - x4)) < 1e-4 and abs(np.degrees(roll - y5)) < 1e-4
    # the nominal IK does not: the coupling error stays
    pitch_n, roll_n = pose_rad(inverse_mm(x4, PITCH), inverse_mm(x4, PITCH), inverse_mm(y5, ROLL),
                               inverse_mm(y5, ROLL), p)
    assert abs(np.degrees(roll_n - y5)) > 0.05


def test_plant_load_changes_pose():
    p = PlantParams()
    s4 = inverse_mm(np.radians(2.0), PITCH)
    s5 = inverse_mm(np.radians(1.0), ROLL)
    a0 = pose_rad(s4, s4, s5, s5, p, 0.0)
    a1 = pose_rad(s4, s4, s5, s5, p, 2500.0)
    assert a0 != a1


def test_monte_carlo_yield_decreases_with_tolerance():
    mc = a.monte_carlo_tolerance([0.01, 0.1], n_tables=300, spec_deg=0.02, seed=1)
    assert mc[0].yield_fraction >= mc[1].yield_fraction
    assert mc[0].max_abs_roll_error_deg.shape == (300,)
    assert 0.0 <= mc[1].yield_fraction < 1.0
