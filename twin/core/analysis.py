"""Numerical analysis (docs/model.md "Numerical analysis"): heat maps, volatility, tolerance design, Monte Carlo yield.

Pure numpy over whole grids (no Python loops over grid points).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .errors import coupling_error_percent, independent_error_percent, independent_error_precise_percent
from .geometry import ANGLE_LIMIT_RAD, PITCH, ROLL, LayerGeometry, PlantParams
from .kinematics import forward_rad, inverse_mm, theta_m_rad
from .plant import solve_pose_rad


_BLOCK_POINTS = 1 << 15   # grid points per block of the heat map (256 KiB of float64)


def stroke_grid_mm(geom: LayerGeometry, step_mm: float = 1.0, exclude_s_m: bool = True) -> np.ndarray:
    """Strokes s_m + k·step inside [s_min, s_max]; s_m itself dropped when ``exclude_s_m`` (M9 is singular there)."""
    if not step_mm > 0:
        raise ValueError(f"stroke step must be > 0 mm, got {step_mm}")
    k_lo = int(np.ceil((geom.s_min_mm - geom.s_m_mm) / step_mm - 1e-9))
    k_hi = int(np.floor((geom.s_max_mm - geom.s_m_mm) / step_mm + 1e-9))
    k = np.arange(k_lo, k_hi + 1)
    if exclude_s_m:
        k = k[k != 0]
    return geom.s_m_mm + k * step_mm


@dataclass(frozen=True)
class HeatMap:
    """values[i, j] at (param[i], stroke[j]); ``param`` is δ or Δr [mm]; values in percent."""

    stroke_mm: np.ndarray
    param_mm: np.ndarray
    values_percent: np.ndarray

    @property
    def extreme_percent(self) -> float:
        """Largest |value|."""
        return float(np.max(np.abs(self.values_percent)))

    @property
    def extreme_deviation_percent(self) -> float:
        """max − min (the paper's "extreme deviation", i.e. the range)."""
        return float(np.max(self.values_percent) - np.min(self.values_percent))


def independent_heat_map(geom: LayerGeometry, stroke_mm: np.ndarray, delta_mm: np.ndarray,
                          method: str = "auto") -> HeatMap:
    """E(δ, s) of M9 on the grid δ × s (paper Fig. 8).

    On each stroke column E is an analytic function of δ (far from the mechanism's ends), so a grid with many
    δ rows is evaluated as a Chebyshev interpolant in δ: E exactly (``independent_error_precise_percent``) at
    N Chebyshev points of [min δ, max δ], coefficients by the discrete cosine sum, then every row at once as
    one (δ, N) × (N, s) matrix product. N = 12, 16, 24, 32, 48 is tried in turn; an N is taken only when its
    last two coefficients are below ``_CHEB_TAIL`` of the column's largest and the interpolant equals the
    exact E on the grid's own two end rows and seven rows between them to ``_CHEB_CHECK`` of the column's
    largest |E| (1e-12: below M9's own rounding, which loses up to ~5 digits to the subtraction x' − x).
    Otherwise, for grids of fewer than ``_CHEB_MIN_ROWS`` rows, and with ``method="direct"``, every point is
    evaluated by M9 directly (``_direct_grid``). Either way the values agree with ``independent_error_percent``
    on the broadcast grid to that function's rounding; tests check both paths against a 50-digit reference.
    """
    if method not in ("auto", "direct"):
        raise ValueError(f"heat map method must be 'auto' or 'direct', got {method!r}")
    s = np.asarray(stroke_mm, dtype=float)
    d = np.asarray(delta_mm, dtype=float)
    x = np.asarray(forward_rad(s, geom))                   # nominal angles; validates the strokes
    if np.any(np.abs(x) < 1e-6):
        independent_error_percent(s, 0.0, geom)           # raises the singular-point error
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{geom.name} delta_mm must be finite")
    grid = _chebyshev_grid(geom, s, d) if method == "auto" and d.size >= _CHEB_MIN_ROWS and s.size else None
    return HeatMap(s, d, _direct_grid(geom, s, d, x) if grid is None else grid)


_CHEB_MIN_ROWS = 64          # below this many δ rows the direct grid costs less than nodes + checks
_CHEB_ORDERS = (12, 16, 24, 32, 48)
_CHEB_TAIL = 1e-13           # last two Chebyshev coefficients ÷ the column's largest coefficient
_CHEB_CHECK = 1e-12          # |interpolant − exact| on the check rows ÷ the column's largest |E|
_CHEB_CHECK_ROWS = 9


def _chebyshev_grid(geom: LayerGeometry, s: np.ndarray, d: np.ndarray) -> np.ndarray | None:
    """The grid as a verified Chebyshev interpolant in δ, or None when none of ``_CHEB_ORDERS`` converges."""
    lo, hi = float(d.min()), float(d.max())
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if not half > 0:
        return None
    t = np.clip((d - center) / half, -1.0, 1.0)          # δ on [−1, 1]
    # check rows: the two ends and the grid rows nearest to seven points evenly spaced between them
    check = np.unique(np.abs(t[:, None] - np.linspace(-1.0, 1.0, _CHEB_CHECK_ROWS)[None, :]).argmin(axis=0))
    exact_check = None
    for n in _CHEB_ORDERS:
        angle = np.pi * (np.arange(n) + 0.5) / n          # Chebyshev points of the first kind
        rows = center + half * np.cos(angle)
        if exact_check is None:                            # the check rows with the first nodes, in one call
            rows = np.concatenate([rows, d[check]])
        try:
            exact = independent_error_precise_percent(s[None, :], rows[:, None], geom)
        except ValueError:
            return None                                   # outside the mechanism: the direct path names it
        if exact_check is None:
            exact, exact_check = exact[:n], exact[n:]
        coef = (2.0 / n) * (np.cos(np.outer(np.arange(n), angle)) @ exact)   # (n, s)
        coef[0] *= 0.5
        scale = np.max(np.abs(coef), axis=0)
        if not (np.all(np.isfinite(coef)) and np.all(np.abs(coef[-2:]) <= _CHEB_TAIL * scale)):
            continue
        basis = np.empty((d.size, n))                     # T_k(t), k < n, by the three-term recurrence
        basis[:, 0] = 1.0
        basis[:, 1] = t
        for k in range(2, n):
            np.multiply(basis[:, k - 1], 2.0 * t, out=basis[:, k])
            basis[:, k] -= basis[:, k - 2]
        grid = basis @ coef
        worst = np.max(np.abs(grid[check] - exact_check), axis=0)
        if np.all(worst <= _CHEB_CHECK * np.max(np.abs(exact_check), axis=0)):
            return grid
    return None


def _direct_grid(geom: LayerGeometry, s: np.ndarray, d: np.ndarray, x: np.ndarray) -> np.ndarray:
    """M9 at every grid point, x the nominal angles at ``s``.

    The arccos argument of M4 separates: (r'² + m² − s²)/(2 r' m) = a(δ) − s²·b(δ) with a = (r'² + m²)/(2 r' m),
    b = 1/(2 r' m), so the grid costs one multiply-add (a (δ, 2) × (2, s) matrix product), one arccos and two
    scalings per point, done block by block of rows that stay in the CPU cache (``independent_error_percent``
    on the broadcast grid gives the same numbers to 1e-9; a test checks).
    """
    r = geom.r_mm + d[:, None]
    m = geom.m_mm
    # row i: argument = b_i·s² + a_i, as a (δ, 2) × (2, s) matrix product (one pass over the grid)
    coef = np.hstack([-1.0 / (2.0 * r * m), (r * r + m * m) / (2.0 * r * m)])
    s2 = np.vstack([s * s, np.ones_like(s)])
    # the argument is monotone in s² on each row: its extremes are at the smallest and largest s²
    ends = coef @ s2[:, [int(np.argmin(s2[0])), int(np.argmax(s2[0]))]] if s.size else np.zeros((d.size, 0))
    clip = bool(ends.size) and (ends.min() < -1.0 or ends.max() > 1.0)
    if clip:  # outside the mechanism: the checked path names it; if it passes, that was the product's rounding
        independent_error_percent(s[None, :], d[:, None], geom)
    shift = theta_m_rad(geom) + x
    scale = 100.0 / x
    grid = np.empty((d.size, s.size))
    rows = max(1, _BLOCK_POINTS // max(1, s.size))   # a block of rows stays in the CPU cache across the passes
    # the per-stroke constants as whole blocks: a same-shape operand is ~2× faster in numpy than broadcasting a
    # row over the block, and the three blocks together still fit the L2 cache
    rows_tile = min(rows, d.size)
    shift_tile = np.tile(shift, (rows_tile, 1))
    scale_tile = np.tile(scale, (rows_tile, 1))
    for i in range(0, d.size, rows):
        g = grid[i:i + rows]
        k = g.shape[0]
        np.matmul(coef[i:i + rows], s2, out=g)
        if clip:
            np.clip(g, -1.0, 1.0, out=g)
        np.arccos(g, out=g)
        np.subtract(g, shift_tile[:k], out=g)
        np.multiply(g, scale_tile[:k], out=g)
    return grid


def coupling_heat_map(geom: LayerGeometry, stroke_mm: np.ndarray, delta_r_mm: np.ndarray, L_mm: float) -> HeatMap:
    """ε(Δr, s) of M6 on the grid Δr × s, x the nominal angle at each stroke (paper Fig. 9)."""
    s = np.asarray(stroke_mm, dtype=float)
    dr = np.asarray(delta_r_mm, dtype=float)
    x = np.asarray(forward_rad(s, geom))
    return HeatMap(s, dr, coupling_error_percent(x[None, :], dr[:, None], L_mm))


def volatility(geom: LayerGeometry, stroke_mm: np.ndarray, deltas_mm) -> list[dict]:
    """Mean μE and population standard deviation σE of E over the strokes, per δ (paper Table 2, Eq. 23)."""
    hm = independent_heat_map(geom, stroke_mm, np.asarray(deltas_mm, dtype=float))
    mu = hm.values_percent.mean(axis=1)
    sigma = hm.values_percent.std(axis=1, ddof=0)
    return [{"delta_mm": float(d), "mu_percent": float(m), "sigma_percent": float(s)}
            for d, m, s in zip(hm.param_mm, mu, sigma)]


def tolerance_mm(geom: LayerGeometry, stroke_mm: np.ndarray, bound_percent: float, delta_max_mm: float = 0.5) -> float:
    """Largest |δ| such that max over the strokes of |E(δ)| ≤ bound for both signs of δ [mm].

    Solved with brentq on max|E(δ)| − bound, which grows monotonically with |δ| (E is odd in δ to first
    order). Returns ``delta_max_mm`` when the bound holds over the whole search range.
    """
    if not bound_percent > 0:
        raise ValueError(f"error bound must be > 0 %, got {bound_percent}")
    s = np.asarray(stroke_mm, dtype=float)

    def excess(delta: float) -> float:
        return float(np.max(np.abs(independent_error_percent(s, delta, geom)))) - bound_percent

    limits = []
    for sign in (1.0, -1.0):
        if excess(sign * delta_max_mm) <= 0:
            limits.append(delta_max_mm)
        else:
            limits.append(brentq(lambda t: excess(sign * t), 0.0, delta_max_mm, xtol=1e-12))
    return float(min(limits))


def target_grid_rad(levels: int = 11, limit_rad: float = ANGLE_LIMIT_RAD) -> tuple[np.ndarray, np.ndarray]:
    """A levels × levels grid of (pitch, roll) targets over ±limit, flattened [rad]."""
    a = np.linspace(-limit_rad, limit_rad, levels)
    p, r = np.meshgrid(a, a, indexing="ij")
    return p.ravel(), r.ravel()


@dataclass(frozen=True)
class MonteCarloClass:
    """Result for one tolerance class: per-table worst pose errors [deg] and the yield."""

    tolerance_mm: float
    max_abs_pitch_error_deg: np.ndarray
    max_abs_roll_error_deg: np.ndarray
    spec_deg: float

    @property
    def yield_fraction(self) -> float:
        ok = (self.max_abs_pitch_error_deg <= self.spec_deg) & (self.max_abs_roll_error_deg <= self.spec_deg)
        return float(np.mean(ok))

    def summary(self) -> dict:
        def stats(v):
            return {"mean": float(np.mean(v)), "p50": float(np.percentile(v, 50)),
                    "p95": float(np.percentile(v, 95)), "max": float(np.max(v))}
        return {"tolerance_mm": self.tolerance_mm, "n_tables": int(self.max_abs_pitch_error_deg.size),
                "spec_deg": self.spec_deg, "yield": self.yield_fraction,
                "max_abs_pitch_error_deg": stats(self.max_abs_pitch_error_deg),
                "max_abs_roll_error_deg": stats(self.max_abs_roll_error_deg)}


def monte_carlo_tolerance(tolerances_mm, n_tables: int = 2000, spec_deg: float = 0.02, seed: int = 0,
                          target_levels: int = 11, pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL,
                          base: PlantParams | None = None,
                          limit_rad: float = ANGLE_LIMIT_RAD) -> list[MonteCarloClass]:
    """Monte Carlo tolerance analysis (docs/model.md "Numerical analysis", beyond the paper).

    For each tolerance class t, draw n_tables tables with δ41, δ42, δ51, δ52 ~ U(−t, t) independently,
    command the nominal inverse kinematics (M3) for a target grid over ±limit_rad, solve the plant pose with
    coupling (docs/model.md "Plant", no load) and record each table's worst |pose − target| per axis. The yield is the
    fraction of tables whose worst error on both axes is within ``spec_deg``.
    """
    base = base or PlantParams()
    rng = np.random.default_rng(seed)
    tp, tr = target_grid_rad(target_levels, limit_rad)
    s4 = inverse_mm(tp, pitch)
    s5 = inverse_mm(tr, roll)
    out = []
    for tol in np.asarray(tolerances_mm, dtype=float):
        d = rng.uniform(-tol, tol, size=(4, n_tables, 1))
        p, r = solve_pose_rad(s4[None, :], s5[None, :], 0.5 * (d[0] + d[1]), 0.5 * (d[2] + d[3]),
                              d[1] - d[0], d[3] - d[2], base.L4_mm, base.L5_mm, pitch, roll)
        out.append(MonteCarloClass(float(tol), np.degrees(np.max(np.abs(p - tp), axis=1)),
                                   np.degrees(np.max(np.abs(r - tr), axis=1)), spec_deg))
    return out


__all__ = ["stroke_grid_mm", "HeatMap", "independent_heat_map", "coupling_heat_map", "volatility",
           "tolerance_mm", "target_grid_rad", "MonteCarloClass", "monte_carlo_tolerance"]
