import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from twin.core import kinematics as k
from twin.core.geometry import PITCH, ROLL, LayerGeometry


def test_theta_m_by_hand():
    # M1 computed by hand: arccos((280² + 320² − 180²) / (2·280·320)) = arccos(148400/179200)
    assert k.theta_m_rad(PITCH) == pytest.approx(math.acos(148400 / 179200), abs=1e-15)
    assert k.theta_m_rad(PITCH) / math.pi == pytest.approx(0.18941, abs=1e-5)
    assert k.theta_m_rad(ROLL) / math.pi == pytest.approx(0.15517, abs=1e-5)


def test_forward_zero_at_s_m_and_by_hand():
    assert k.forward_rad(PITCH.s_m_mm, PITCH) == pytest.approx(0.0, abs=1e-14)
    s = 200.0
    expected = math.acos((280**2 + 320**2 - s**2) / (2 * 280 * 320)) - math.acos(148400 / 179200)
    assert k.forward_rad(s, PITCH) == pytest.approx(expected, rel=1e-14)
    # M4: the contour error enters r' only
    d = 0.1
    r = 280 + d
    expected_d = math.acos((r**2 + 320**2 - s**2) / (2 * r * 320)) - math.acos(148400 / 179200)
    assert k.forward_rad(s, PITCH, d) == pytest.approx(expected_d, rel=1e-14)


def test_inverse_by_hand_and_m5():
    x = 0.05
    th = k.theta_m_rad(ROLL)
    assert k.inverse_mm(x, ROLL) == pytest.approx(math.sqrt(330**2 + 280**2 - 2 * 280 * 330 * math.cos(x + th)))
    dr = -0.3
    exp = math.sqrt(330**2 + 280**2 + 280 * dr - (2 * 280 + dr) * 330 * math.cos(x + th))
    assert k.inverse_mm(x, ROLL, dr) == pytest.approx(exp, rel=1e-14)


def test_arrays_vectorised():
    s = np.linspace(PITCH.s_min_mm, PITCH.s_max_mm, 7)
    x = k.forward_rad(s, PITCH)
    assert x.shape == (7,)
    assert np.all(np.diff(x) > 0)


@settings(max_examples=200, deadline=None)
@given(st.floats(PITCH.s_min_mm, PITCH.s_max_mm), st.sampled_from([PITCH, ROLL]))
def test_ik_of_fk_is_identity(s, geom):
    s = min(max(s, geom.s_min_mm), geom.s_max_mm)
    assert k.inverse_mm(k.forward_rad(s, geom), geom, check=False) == pytest.approx(s, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.08, 0.08), st.floats(-0.08, 0.08))
def test_m7_reduces_to_m3(x4, y5):
    s4, s5 = k.compensated_inverse_mm(x4, y5, 0.0, 0.0)
    assert s4 == pytest.approx(k.inverse_mm(x4, PITCH))
    assert s5 == pytest.approx(k.inverse_mm(y5, ROLL))


def test_m7_by_hand():
    x4, y5, dr4, dr5 = 0.03, -0.02, -0.25, -0.65
    th4, th5 = k.theta_m_rad(PITCH), k.theta_m_rad(ROLL)
    e4 = math.atan(dr5 * math.cos(y5) / 250.9)
    e5 = math.atan(dr4 * math.cos(x4) / 132.4)
    s4 = math.sqrt(320**2 + 280**2 + 280 * dr4 - (560 + dr4) * 320 * math.cos(x4 - e4 + th4))
    s5 = math.sqrt(330**2 + 280**2 + 280 * dr5 - (560 + dr5) * 330 * math.cos(y5 - e5 + th5))
    got = k.compensated_inverse_mm(x4, y5, dr4, dr5, 132.4, 250.9)
    assert got[0] == pytest.approx(s4, rel=1e-14) and got[1] == pytest.approx(s5, rel=1e-14)


def test_linear_fit_is_computed_and_close_to_paper():
    f = k.linear_fit(PITCH)
    # paper: 0.20555 deg/mm; we recompute, so only the ballpark is checked here (README lists both)
    assert f.slope_deg_per_mm == pytest.approx(0.2055, abs=5e-4)
    assert f.inverse_slope_mm_per_deg == pytest.approx(1 / f.slope_deg_per_mm)
    assert f.r2 > 0.9999
    # changing the geometry changes the fit: it is not a constant
    other = LayerGeometry("x", 300.0, 320.0, 180.0, 204.3, 155.6, 210.0, 132.4)
    assert k.linear_fit(other).slope_deg_per_mm != pytest.approx(f.slope_deg_per_mm, abs=1e-4)
    # the baseline inverse hits s_m-ish at 0 deg
    assert k.linear_inverse_mm(0.0, f, PITCH) == pytest.approx(f.inverse_intercept_mm)


def test_out_of_mechanism_raises_with_value():
    with pytest.raises(ValueError, match=r"700.*arccos"):
        k.forward_rad(700.0, PITCH)
    with pytest.raises(ValueError, match="beyond the stroke range"):
        k.inverse_mm(np.radians(8.0), PITCH)
    with pytest.raises(ValueError, match="finite"):
        k.forward_rad(np.nan, PITCH)
    with pytest.raises(ValueError, match=r"204\.3"):
        k.linear_inverse_mm(np.radians(7.0), k.linear_fit(PITCH), PITCH)


def test_bad_geometry_refused():
    with pytest.raises(ValueError, match="positive"):
        LayerGeometry("bad", -280.0, 320.0, 180.0, 204.3, 155.6, 210.0, 132.4)
    with pytest.raises(ValueError, match="s_min_mm < s_m_mm"):
        LayerGeometry("bad", 280.0, 320.0, 210.0, 204.3, 155.6, 210.0, 132.4)
