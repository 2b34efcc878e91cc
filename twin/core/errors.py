"""Error models (docs/model.md "Equations"): the coupling error (M6) and the independent error (M9), in percent.

Both are relative to the driving angle x and so are singular at x = 0 (stroke s_m). Callers exclude
|x| < ``min_abs_angle_rad``; a point that close to 0 raises ValueError instead of returning inf/NaN.
"""
from __future__ import annotations

import numpy as np

from .geometry import LayerGeometry
from .kinematics import coupling_rad, forward_rad, theta_m_rad

#: Below this |x| [rad] a relative error is undefined (1e-6 rad = 5.7e-5 deg).
MIN_ABS_ANGLE_RAD = 1e-6


def _check_not_singular(x: np.ndarray, what: str, min_abs_angle_rad: float) -> None:
    bad = np.abs(x) < min_abs_angle_rad
    if np.any(bad):
        raise ValueError(
            f"{what}: |angle| {float(np.abs(np.broadcast_to(x, bad.shape)[bad]).flat[0]):.3g} rad is below "
            f"{min_abs_angle_rad:g} rad, where a relative error is undefined; exclude the stroke s_m"
        )


def independent_error_percent(stroke_mm, delta_mm, geom: LayerGeometry,
                              min_abs_angle_rad: float = MIN_ABS_ANGLE_RAD):
    """Independent error E = (x' − x) / x × 100 % (M9).

    x' is the forward kinematics (M4) with r' = r + δ and nominal θ_m, x the nominal M2, at the same stroke.
    ``stroke_mm`` and ``delta_mm`` broadcast (e.g. a heat map over stroke × δ).
    """
    s = np.asarray(stroke_mm, dtype=float)
    x = np.asarray(forward_rad(s, geom))
    _check_not_singular(x, f"{geom.name} independent error", min_abs_angle_rad)
    x_err = np.asarray(forward_rad(s, geom, delta_mm))
    out = (x_err - x) / x * 100.0
    return out if out.ndim else float(out)


def independent_error_precise_percent(stroke_mm, delta_mm, geom: LayerGeometry,
                                      min_abs_angle_rad: float = MIN_ABS_ANGLE_RAD):
    """E of M9 without the cancellation of x' − x [%] (the same quantity as ``independent_error_percent``).

    With u = (r² + m² − s²)/(2 r m), θ = arccos u and θ' = arccos u' for r' = r + δ: x' − x = θ' − θ, and
    u' − u = δ (r r' − m² + s²)/(2 r r' m) exactly, so cos θ' − cos θ = −2 sin((θ' + θ)/2) sin((θ' − θ)/2) gives
    x' − x = −2 arcsin((u' − u) / (2 sin((θ' + θ)/2))) with every factor to full relative precision; x itself
    likewise from u − u_m = (s_m − s)(s_m + s)/(2 r m). M9's subtractions lose about log10(θ/(x' − x)) digits
    (up to ~5 on the paper's grids); this loses none. Three more transcendentals per point than M9, so
    ``independent_heat_map`` uses it only on the few rows it evaluates exactly.
    """
    s = np.asarray(stroke_mm, dtype=float)
    d = np.asarray(delta_mm, dtype=float)
    x_nom = np.asarray(forward_rad(s, geom))
    _check_not_singular(x_nom, f"{geom.name} independent error", min_abs_angle_rad)
    x_err = np.asarray(forward_rad(s, geom, d))            # validates δ and the mechanism
    r, m, s_m = geom.r_mm, geom.m_mm, geom.s_m_mm
    theta_m = theta_m_rad(geom)
    r_err = r + d
    du = d * (r * r_err - m * m + s * s) / (2.0 * r * r_err * m)
    with np.errstate(divide="ignore", invalid="ignore"):     # θ = θ' = 0 or π (the mechanism's end): NaN
        dx = -2.0 * np.arcsin(0.5 * du / np.sin(0.5 * (x_err + x_nom) + theta_m))
        x = -2.0 * np.arcsin((s_m - s) * (s_m + s) / (4.0 * r * m) / np.sin(0.5 * x_nom + theta_m))
    out = dx / x * 100.0
    return out if out.ndim else float(out)


def coupling_error_percent(angle_rad, delta_r_mm, L_mm: float,
                           min_abs_angle_rad: float = MIN_ABS_ANGLE_RAD):
    """Coupling error ε = arctan(Δr · cos(x) / L) / x × 100 % (M6, paper Eq. 10/11).

    x is the driving layer's angle, Δr its side difference and L its groove spacing; the result is the
    error induced about the other axis relative to x.
    """
    x = np.asarray(angle_rad, dtype=float)
    _check_not_singular(x, "coupling error", min_abs_angle_rad)
    out = np.asarray(coupling_rad(delta_r_mm, x, L_mm)) / x * 100.0
    return out if out.ndim else float(out)
