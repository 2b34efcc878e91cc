"""Kinematics of one circular-groove pulley layer: models M1–M5, M7, M8 (docs/model.md "Equations").

Pure numpy; every function takes scalars or arrays (broadcast together) and returns floats or arrays.
Lengths in mm, angles in rad (names ending in ``_deg`` are degrees). A value outside the mechanism
raises ``ValueError`` naming the value and the limit; no function returns a silent NaN.

When every argument is a Python float, the same expressions are evaluated with ``math`` instead of numpy
(``_xp``): one FMU step calls these on scalars, where numpy's per-call overhead is ~50× the arithmetic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import PITCH, ROLL, LayerGeometry


def _first_bad(values: np.ndarray, bad: np.ndarray) -> float:
    return float(np.broadcast_to(values, bad.shape)[bad].flat[0])


def _checked_arccos(arg: np.ndarray, what: str, values: np.ndarray, unit: str) -> np.ndarray:
    """arccos that refuses arguments outside [-1, 1] (a triangle that cannot close)."""
    bad = ~(np.abs(arg) <= 1.0)  # also catches NaN
    if np.any(bad):
        value = _first_bad(values, bad)
        raise ValueError(
            f"{what} {value!r} {unit} is outside the mechanism: arccos argument "
            f"{_first_bad(arg, bad)!r} leaves [-1, 1]"
        )
    return np.arccos(arg)


class _ScalarMath:
    """The numpy names used here, for Python floats."""

    arccos = staticmethod(math.acos)
    cos = staticmethod(math.cos)
    sqrt = staticmethod(math.sqrt)
    arctan = staticmethod(math.atan)
    maximum = staticmethod(max)


def _xp(*values):
    """``_ScalarMath`` when all values are Python numbers, else numpy."""
    for v in values:
        if type(v) is not float and type(v) is not int:
            return np
    return _ScalarMath


def _finite(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {_first_bad(a, ~np.isfinite(a))!r}")
    return a


def theta_m_rad(geom: LayerGeometry) -> float:
    """Start angle θ_m = arccos((r² + m² − s_m²) / (2 r m))  (M1) [rad].

    Kept on the (frozen, so never changing) geometry object after the first call: an FMU step needs it several
    times, and hashing the dataclass for a cache lookup costs more than the lookup saves."""
    try:
        return geom.__dict__["_theta_m_rad"]
    except KeyError:
        pass
    arg = (geom.r_mm**2 + geom.m_mm**2 - geom.s_m_mm**2) / (2.0 * geom.r_mm * geom.m_mm)
    theta = float(_checked_arccos(np.asarray(arg), f"{geom.name} s_m_mm", np.asarray(geom.s_m_mm), "mm"))
    object.__setattr__(geom, "_theta_m_rad", theta)
    return theta


def forward_rad(stroke_mm, geom: LayerGeometry, delta_mm=0.0):
    """Layer angle from the cylinder length (M2; with a contour error δ, M4) [rad].

    x(s) = arccos((r'² + m² − s²) / (2 r' m)) − θ_m with r' = r + δ and θ_m of the nominal geometry.
    Raises ValueError when the arccos argument leaves [-1, 1].
    """
    if _xp(stroke_mm, delta_mm) is _ScalarMath:
        if not (math.isfinite(stroke_mm) and math.isfinite(delta_mm)):
            _finite(stroke_mm, f"{geom.name} stroke_mm"), _finite(delta_mm, f"{geom.name} delta_mm")
        s, r = stroke_mm, geom.r_mm + delta_mm
    else:
        s = _finite(stroke_mm, f"{geom.name} stroke_mm")
        r = geom.r_mm + _finite(delta_mm, f"{geom.name} delta_mm")
    m = geom.m_mm
    arg = (r * r + m * m - s * s) / (2.0 * r * m)
    if type(arg) is float:
        if not -1.0 <= arg <= 1.0:
            _checked_arccos(np.asarray(arg), f"{geom.name} stroke", np.asarray(s), "mm")
        return math.acos(arg) - theta_m_rad(geom)
    x = _checked_arccos(arg, f"{geom.name} stroke", s, "mm") - theta_m_rad(geom)
    return x if x.ndim else float(x)


def forward_scalar_rad(stroke_mm: float, geom: LayerGeometry, delta_mm: float = 0.0) -> float:
    """``forward_rad`` for Python floats with no dispatch (the same operations; bad values go to
    ``forward_rad`` for its error)."""
    if not (math.isfinite(stroke_mm) and math.isfinite(delta_mm)):
        return forward_rad(stroke_mm, geom, delta_mm)
    r, m = geom.r_mm + delta_mm, geom.m_mm
    arg = (r * r + m * m - stroke_mm * stroke_mm) / (2.0 * r * m)
    if not -1.0 <= arg <= 1.0:
        return forward_rad(stroke_mm, geom, delta_mm)
    return math.acos(arg) - theta_m_rad(geom)


def check_stroke_range(stroke_mm, geom: LayerGeometry, what: str = "stroke") -> None:
    """Raise ValueError if a stroke lies beyond the cylinders' end stops [end_stop_min_mm, end_stop_max_mm]."""
    lo, hi = geom.end_stop_min_mm, geom.end_stop_max_mm
    if type(stroke_mm) is float and lo <= stroke_mm <= hi:
        return
    s = np.asarray(stroke_mm, dtype=float)
    bad = ~((s >= lo) & (s <= hi))
    if np.any(bad):
        value = _first_bad(s, bad)
        raise ValueError(
            f"{geom.name} {what} {value:.4f} mm is beyond the stroke range: end stops at "
            f"[{lo:.1f}, {hi:.1f}] mm (working range {geom.s_min_mm}/{geom.s_max_mm} mm)"
        )


def inverse_mm(angle_rad, geom: LayerGeometry, delta_r_mm=0.0, check: bool = True):
    """Cylinder length for a layer angle (M3; with a side difference Δr, M5) [mm].

    s(x) = sqrt(m² + r² + r·Δr − (2r + Δr)·m·cos(x + θ_m)); Δr = 0 gives the nominal M3.
    With ``check`` the result must lie within the stroke limits, else ValueError names the angle.
    """
    xp = _xp(angle_rad, delta_r_mm)
    if xp is np or not (math.isfinite(angle_rad) and math.isfinite(delta_r_mm)):
        x = _finite(angle_rad, f"{geom.name} angle_rad")
        dr = _finite(delta_r_mm, f"{geom.name} delta_r_mm")
    else:
        x, dr = angle_rad, delta_r_mm
    r, m = geom.r_mm, geom.m_mm
    s2 = m * m + r * r + r * dr - (2.0 * r + dr) * m * xp.cos(x + theta_m_rad(geom))
    s = xp.sqrt(xp.maximum(s2, 0.0))
    if xp is _ScalarMath:
        if check:
            _check_angle_stroke(s, x, geom)
        return s
    if check:
        try:
            check_stroke_range(s, geom, "stroke")
        except ValueError as exc:
            bad = ~((s >= geom.end_stop_min_mm) & (s <= geom.end_stop_max_mm))
            angle = _first_bad(x, bad)
            raise ValueError(f"{geom.name} angle {angle:.6f} rad ({np.degrees(angle):.4f} deg): {exc}") from None
    return s if s.ndim else float(s)


def _check_angle_stroke(s, x, geom: LayerGeometry) -> None:
    try:
        check_stroke_range(s, geom, "stroke")
    except ValueError as exc:
        raise ValueError(f"{geom.name} angle {x:.6f} rad ({math.degrees(x):.4f} deg): {exc}") from None


def inverse_with_radius_mm(angle_rad, geom: LayerGeometry, delta_mm=0.0, check: bool = True):
    """Exact inverse of M4: s(x) = sqrt(m² + r'² − 2 r' m cos(x + θ_m)), r' = r + δ, nominal θ_m [mm].

    M5 is this with δ = Δr/2 and the Δr²/4 term dropped.
    """
    if _xp(angle_rad, delta_mm) is _ScalarMath and math.isfinite(angle_rad) and math.isfinite(delta_mm):
        r, m = geom.r_mm + delta_mm, geom.m_mm
        s = math.sqrt(max(m * m + r * r - 2.0 * r * m * math.cos(angle_rad + theta_m_rad(geom)), 0.0))
        if check:
            _check_angle_stroke(s, angle_rad, geom)
        return s
    x = _finite(angle_rad, f"{geom.name} angle_rad")
    r = geom.r_mm + _finite(delta_mm, f"{geom.name} delta_mm")
    m = geom.m_mm
    s = np.sqrt(np.maximum(m * m + r * r - 2.0 * r * m * np.cos(x + theta_m_rad(geom)), 0.0))
    if check:
        check_stroke_range(s, geom, "stroke")
    return s if s.ndim else float(s)


def coupling_rad(delta_r_mm, angle_rad, L_mm):
    """Coupling angle a layer's side difference induces about the other axis (M6) [rad].

    e = arctan(Δr · cos(x) / L), x the layer's own angle, L its groove spacing.
    """
    if _xp(delta_r_mm, angle_rad) is _ScalarMath:
        return math.atan(delta_r_mm * math.cos(angle_rad) / L_mm)
    out = np.arctan(np.asarray(delta_r_mm, dtype=float) * np.cos(angle_rad) / L_mm)
    return out if out.ndim else float(out)


def compensated_inverse_mm(pitch_rad, roll_rad, delta_r4_mm, delta_r5_mm, L4_mm=PITCH.L_mm,
                           L5_mm=ROLL.L_mm, pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL,
                           check: bool = True):
    """Compensated inverse kinematics of both layers (M7, paper Eq. 12/13 with its typos fixed) [mm].

    s4 = M5_4(x4 − arctan(Δr5·cos(y5)/L5); Δr4),  s5 = M5_5(y5 − arctan(Δr4·cos(x4)/L4); Δr5).
    Returns (s4, s5). With Δr4 = Δr5 = 0 this is the nominal M3 of both layers.
    """
    if _xp(pitch_rad, roll_rad, delta_r4_mm, delta_r5_mm) is _ScalarMath:
        x4, y5 = pitch_rad, roll_rad
    else:
        x4 = np.asarray(pitch_rad, dtype=float)
        y5 = np.asarray(roll_rad, dtype=float)
    s4 = inverse_mm(x4 - coupling_rad(delta_r5_mm, y5, L5_mm), pitch, delta_r4_mm, check=check)
    s5 = inverse_mm(y5 - coupling_rad(delta_r4_mm, x4, L4_mm), roll, delta_r5_mm, check=check)
    return s4, s5


def load_aware_inverse_mm(pitch_rad, roll_rad, delta_r4_mm, delta_r5_mm, mean_delta4_mm, mean_delta5_mm,
                          deflection_mm, L4_mm=PITCH.L_mm, L5_mm=ROLL.L_mm, pitch: LayerGeometry = PITCH,
                          roll: LayerGeometry = ROLL, check: bool = True):
    """Load-aware compensated inverse kinematics (beyond the paper) [mm].

    M7's coupling terms with the exact M4 inverse at the loaded effective radius r + δ̄ − d:
    s4 = M4⁻¹_4(x4 − arctan(Δr5·cos(y5)/L5); δ̄4 − d),  s5 = M4⁻¹_5(y5 − arctan(Δr4·cos(x4)/L4); δ̄5 − d),
    δ̄ the layer's mean contour error, d the pulley-support deflection under the payload.
    """
    s4 = inverse_with_radius_mm(pitch_rad - coupling_rad(delta_r5_mm, roll_rad, L5_mm), pitch,
                                mean_delta4_mm - deflection_mm, check=check)
    s5 = inverse_with_radius_mm(roll_rad - coupling_rad(delta_r4_mm, pitch_rad, L4_mm), roll,
                                mean_delta5_mm - deflection_mm, check=check)
    return s4, s5


@dataclass(frozen=True)
class LinearFit:
    """Least-squares line x[deg] = slope·s + intercept over [s_min, s_max] (M8) and its inverse."""

    slope_deg_per_mm: float
    intercept_deg: float
    r2: float
    max_abs_residual_deg: float
    n_points: int

    @property
    def inverse_slope_mm_per_deg(self) -> float:
        return 1.0 / self.slope_deg_per_mm

    @property
    def inverse_intercept_mm(self) -> float:
        return -self.intercept_deg / self.slope_deg_per_mm

    def as_dict(self) -> dict:
        return {
            "slope_deg_per_mm": self.slope_deg_per_mm,
            "intercept_deg": self.intercept_deg,
            "inverse_slope_mm_per_deg": self.inverse_slope_mm_per_deg,
            "inverse_intercept_mm": self.inverse_intercept_mm,
            "r2": self.r2,
            "max_abs_residual_deg": self.max_abs_residual_deg,
            "n_points": self.n_points,
        }


def linear_fit(geom: LayerGeometry, n_points: int = 1001) -> LinearFit:
    """Fit the line of M8 to the exact forward kinematics on ``n_points`` uniform strokes in [s_min, s_max]."""
    if n_points < 2:
        raise ValueError(f"n_points must be >= 2, got {n_points}")
    s = np.linspace(geom.s_min_mm, geom.s_max_mm, n_points)
    x_deg = np.degrees(forward_rad(s, geom))
    slope, intercept = np.polyfit(s, x_deg, 1)
    resid = x_deg - (slope * s + intercept)
    r2 = 1.0 - np.sum(resid**2) / np.sum((x_deg - x_deg.mean()) ** 2)
    return LinearFit(float(slope), float(intercept), float(r2), float(np.max(np.abs(resid))), n_points)


def linear_inverse_mm(angle_rad, fit: LinearFit, geom: LayerGeometry, check: bool = True):
    """Uncompensated baseline controller (M8 inverse): s = x[deg]/slope − intercept/slope [mm]."""
    if type(angle_rad) is float and math.isfinite(angle_rad):
        s = math.degrees(angle_rad) * fit.inverse_slope_mm_per_deg + fit.inverse_intercept_mm
        if check:
            check_stroke_range(s, geom, "linear-model stroke")
        return s
    x = _finite(angle_rad, f"{geom.name} angle_rad")
    s = np.degrees(x) * fit.inverse_slope_mm_per_deg + fit.inverse_intercept_mm
    if check:
        check_stroke_range(s, geom, "linear-model stroke")
    return s if s.ndim else float(s)
