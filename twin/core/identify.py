"""Identification of the side differences β = (Δr4, Δr5) (docs/model.md "Identification", paper Eq. 24–28).

Model: the compensated inverse kinematics M7 as f(x4, y5; β) evaluated at the *measured* angles; the
residual is measured stroke − model stroke [mm] of the layer that was moved. Both layers' rows are fitted
jointly with Levenberg–Marquardt (``scipy.optimize.least_squares(method="lm")``) from β0 = 0.

The extended model adds zero offsets: a stroke-sensor offset per layer (o_s4, o_s5, mm, added to the model
stroke). An inclinometer offset per axis is equivalent to a stroke offset to first order (the stroke is
almost linear in the angle, 4.87 mm/deg), so fitting both is singular; the fit reports the stroke form and
the equivalent inclinometer offset o_s / (ds/dx).

The load model adds the support compliance c [mm/kg] (rows need a payload): r' = r + δ̄ − c·M, from
identification runs at two payloads (docs/model.md "Plant": the deflection the stroke sensor cannot see).

The mean-radius model frees each layer's mean contour error δ̄ = (δ1 + δ2)/2: M5/M7 write the effective radius
as r + Δr/2, which is exact only when side 1 is the datum (δ1 = 0). With δ1 ≠ 0 the plain model is
misspecified and its Δr are biased (by ~0.01 mm for δ1 = 0.1 mm, many standard errors). The mean-radius
model, s = sqrt(m² + r'² − 2 r' m cos(x − coupling + θ_m)) with r' = r + δ̄ (the exact inverse of M4), gives
unbiased Δr for any δ1, δ2; δ̄ is identified from how the radius sensitivity ∂s/∂r varies along the stroke.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import PITCH, ROLL, LayerGeometry
from .kinematics import compensated_inverse_mm, coupling_rad, inverse_with_radius_mm, linear_fit

LAYER_CODES = ("pitch", "roll")

#: A fit is refused as not identifiable when a layer has fewer distinct poses (or distinct strokes) than this,
MIN_DISTINCT_POSES = 2
#: or when the condition number of the column-scaled JᵀJ exceeds this (a near-singular fit: its standard
#: errors and intervals would mean nothing), or when the covariance is not finite.
MAX_SCALED_CONDITION = 1e10


class NotIdentifiable(ValueError):
    """The data cannot determine the model's parameters; the message says why."""


@dataclass(frozen=True)
class IdentificationData:
    """One row per settled pose. ``layer`` holds "pitch" or "roll": the layer that was moved."""

    layer: np.ndarray
    target_pitch_rad: np.ndarray
    target_roll_rad: np.ndarray
    actual_pitch_rad: np.ndarray
    actual_roll_rad: np.ndarray
    stroke_mm: np.ndarray
    payload_kg: np.ndarray | None = None   # optional; zeros when absent

    def __post_init__(self) -> None:
        n = len(self.layer)
        if self.payload_kg is None:
            object.__setattr__(self, "payload_kg", np.zeros(n))
        for name in ("target_pitch_rad", "target_roll_rad", "actual_pitch_rad", "actual_roll_rad", "stroke_mm",
                     "payload_kg"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != (n,):
                raise ValueError(f"{name} has shape {a.shape}, expected ({n},)")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} row {int(np.flatnonzero(~np.isfinite(a))[0]) + 1} is not finite")
            object.__setattr__(self, name, a)
        layer = np.asarray(self.layer, dtype=str)
        bad = ~np.isin(layer, LAYER_CODES)
        if np.any(bad):
            raise ValueError(f"layer row {int(np.flatnonzero(bad)[0]) + 1} is {layer[bad][0]!r}, expected pitch or roll")
        object.__setattr__(self, "layer", layer)

    @property
    def n_rows(self) -> int:
        return len(self.layer)

    @property
    def is_pitch(self) -> np.ndarray:
        return self.layer == "pitch"


def t95(dof: int) -> float:
    """The two-sided 95 % quantile of Student's t with ``dof`` degrees of freedom: ``scipy.stats.t.ppf(0.975,
    dof)``, computed by the function it calls (``scipy.special.stdtrit``, the same bits) because importing
    scipy.stats costs ~0.8 s of CPU in every command that fits or follows a record."""
    from scipy.special import stdtrit

    return float(stdtrit(dof, 0.975))


@dataclass
class FitResult:
    """Everything the report needs about one fit; units mm (strokes, Δr) and mm² (SSE)."""

    model: str
    names: list
    beta: np.ndarray
    residual_mm: np.ndarray
    jacobian: np.ndarray          # J_ij = ∂f(x_i, β)/∂β_j at β̂ (of the model, not of the residual)
    sse_mm2: dict
    r2: dict
    n_rows: int
    layer: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def n_params(self) -> int:
        return len(self.beta)

    @property
    def jtj(self) -> np.ndarray:
        return self.jacobian.T @ self.jacobian

    @property
    def condition_number(self) -> float:
        return float(np.linalg.cond(self.jtj))

    @property
    def sensitivity(self) -> np.ndarray:
        """S = (JᵀJ)⁻¹ Jᵀ: Δβ ≈ S Δy (paper Eq. 27)."""
        return np.linalg.solve(self.jtj, self.jacobian.T)

    @property
    def sigma2_mm2(self) -> float:
        """σ̂² = SSE / (n − p)."""
        return float(np.sum(self.residual_mm**2) / (self.n_rows - self.n_params))

    @property
    def covariance(self) -> np.ndarray:
        return self.sigma2_mm2 * np.linalg.inv(self.jtj)

    @property
    def std_err(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    def ci95(self) -> np.ndarray:
        t = t95(self.n_rows - self.n_params)
        return np.column_stack([self.beta - t * self.std_err, self.beta + t * self.std_err])

    @property
    def aic(self) -> float:
        """AIC for Gaussian residuals: n ln(SSE/n) + 2p."""
        sse = float(np.sum(self.residual_mm**2))
        return float(self.n_rows * np.log(max(sse, 1e-300) / self.n_rows) + 2 * self.n_params)


MODELS = {
    "plain": ["delta_r4_mm", "delta_r5_mm"],
    "extended": ["delta_r4_mm", "delta_r5_mm", "offset_stroke4_mm", "offset_stroke5_mm"],
    "radius": ["delta_r4_mm", "delta_r5_mm", "mean_delta4_mm", "mean_delta5_mm"],
    "load": ["delta_r4_mm", "delta_r5_mm", "mean_delta4_mm", "mean_delta5_mm", "compliance_mm_per_kg"],
}


def _model_mm(beta, data: IdentificationData, L4_mm, L5_mm, model: str, pitch, roll) -> np.ndarray:
    x4, y5 = data.actual_pitch_rad, data.actual_roll_rad
    if model in ("radius", "load"):
        d = beta[4] * data.payload_kg if model == "load" else 0.0
        s4 = inverse_with_radius_mm(x4 - coupling_rad(beta[1], y5, L5_mm), pitch, beta[2] - d, check=False)
        s5 = inverse_with_radius_mm(y5 - coupling_rad(beta[0], x4, L4_mm), roll, beta[3] - d, check=False)
    else:
        s4, s5 = compensated_inverse_mm(x4, y5, beta[0], beta[1], L4_mm, L5_mm, pitch, roll, check=False)
        if model == "extended":
            s4 = s4 + beta[2]
            s5 = s5 + beta[3]
    return np.where(data.is_pitch, s4, s5)


def _r2_per_layer(data: IdentificationData, resid: np.ndarray) -> tuple[dict, dict]:
    sse, r2 = {}, {}
    for name in LAYER_CODES:
        sel = data.layer == name
        if not np.any(sel):
            continue
        y = data.stroke_mm[sel]
        sse[name] = float(np.sum(resid[sel] ** 2))
        sst = float(np.sum((y - y.mean()) ** 2))
        r2[name] = 1.0 - sse[name] / sst if sst > 0 else float("nan")
    return sse, r2


def fit(data: IdentificationData, L4_mm: float = PITCH.L_mm, L5_mm: float = ROLL.L_mm,
        model: str = "plain", pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL) -> FitResult:
    """Fit β by Levenberg–Marquardt: ``model`` "plain" β = (Δr4, Δr5) (M7, the paper's); "extended" adds stroke
    offsets o_s4, o_s5; "radius" adds the mean contour errors δ̄4, δ̄5 (see the module docstring).

    Raises ValueError when there are fewer rows than parameters or the fit does not converge.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; one of {', '.join(MODELS)}")
    names = list(MODELS[model])
    p = len(names)
    if data.n_rows <= p:
        raise ValueError(f"{data.n_rows} rows cannot identify {p} parameters (need more than {p})")
    if model != "plain" and not (np.any(data.is_pitch) and np.any(~data.is_pitch)):
        raise ValueError(f"the {model} model needs rows of both layers")
    if model == "load" and np.ptp(data.payload_kg) <= 0:
        raise ValueError("the load model needs rows at two or more payloads (column payload_kg)")
    _check_poses(data, p)

    def resid(beta):
        return data.stroke_mm - _model_mm(beta, data, L4_mm, L5_mm, model, pitch, roll)

    x_scale = np.ones(p)
    if model == "load":
        x_scale[4] = 1e-4  # mm/kg: the compliance is ~1e-4, the other parameters ~1e-1
    from scipy.optimize import least_squares   # here, not at import (see ``ci95``)

    sol = least_squares(resid, np.zeros(p), method="lm", x_scale=x_scale)
    if not sol.success:
        raise ValueError(f"Levenberg-Marquardt did not converge: {sol.message}")
    residual = resid(sol.x)
    sse, r2 = _r2_per_layer(data, residual)
    result = FitResult(model, names, sol.x, residual, -sol.jac, sse, r2, data.n_rows, data.layer.copy())
    if model == "extended":
        # equivalent inclinometer offsets: o_angle = −o_s / (ds/dx) with ds/dx of the M8 line [mm/deg]
        result.extra["equivalent_incl_offset_deg"] = {
            "pitch": float(-sol.x[2] * linear_fit(pitch).slope_deg_per_mm),
            "roll": float(-sol.x[3] * linear_fit(roll).slope_deg_per_mm),
        }
    _check_fit(result)
    return result


def _check_poses(data: IdentificationData, p: int) -> None:
    """Refuse data with too few distinct poses: per layer ≥ MIN_DISTINCT_POSES poses and strokes, > p in all."""
    poses = np.round(np.column_stack([data.actual_pitch_rad, data.actual_roll_rad]), 9)
    n_all = len(np.unique(poses, axis=0))
    for name in LAYER_CODES:
        sel = data.layer == name
        if not np.any(sel):
            continue
        n_pose = len(np.unique(poses[sel], axis=0))
        n_stroke = len(np.unique(np.round(data.stroke_mm[sel], 9)))
        if min(n_pose, n_stroke) < MIN_DISTINCT_POSES:
            raise NotIdentifiable(f"not identifiable: the {int(sel.sum())} {name} rows have {n_pose} distinct pose(s) "
                                  f"and {n_stroke} distinct stroke(s); need at least {MIN_DISTINCT_POSES} of each")
    if n_all <= p:
        raise NotIdentifiable(f"not identifiable: {n_all} distinct poses cannot determine {p} parameters")


def _check_fit(res: FitResult) -> None:
    """Refuse a fit whose JᵀJ is (nearly) singular or whose covariance is not finite."""
    J = res.jacobian
    norms = np.linalg.norm(J, axis=0)
    if not np.all(np.isfinite(J)) or np.any(norms == 0):
        zero = [n for n, v in zip(res.names, norms) if not v > 0]
        raise NotIdentifiable(f"not identifiable: the data do not depend on {', '.join(zero) or 'the parameters'}")
    cond = float(np.linalg.cond((J / norms).T @ (J / norms)))
    if not cond <= MAX_SCALED_CONDITION:
        raise NotIdentifiable(f"not identifiable: JᵀJ is singular or nearly so (scaled condition number {cond:.3g} "
                              f"> {MAX_SCALED_CONDITION:g}); the poses do not separate {', '.join(res.names)}")
    with np.errstate(all="ignore"):
        try:
            se = res.std_err
        except np.linalg.LinAlgError:
            se = np.array([np.nan])
    if not np.all(np.isfinite(se)):
        raise NotIdentifiable("not identifiable: the covariance of the estimate is not finite")


def compensated_model_text(beta, L4_mm: float, L5_mm: float, pitch: LayerGeometry = PITCH,
                           roll: LayerGeometry = ROLL) -> list[str]:
    """The compensated inverse kinematics written out with numbers (like the paper's Eq. 29/30)."""
    from .kinematics import theta_m_rad

    lines = []
    for g, dr, other_dr, other_L, x, y in ((pitch, beta[0], beta[1], L5_mm, "x4", "y5"),
                                           (roll, beta[1], beta[0], L4_mm, "y5", "x4")):
        a = g.m_mm**2 + g.r_mm**2 + g.r_mm * dr
        b = (2 * g.r_mm + dr) * g.m_mm
        k = other_dr / other_L
        sub = "4" if g is pitch else "5"
        lines.append(f"s{sub} = sqrt({a:.1f} - {b:.1f}*cos({x} - arctan({k:+.6f}*cos({y})) + "
                     f"{theta_m_rad(g) / np.pi:.4f}*pi))")
    return lines
