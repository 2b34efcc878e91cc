"""Tracking a table's side differences over time (``twin shadow``): settled poses in a record, Δr4/Δr5 re-estimated
over a sliding window of them, and drift events. Pure numpy/scipy.

Settled pose: a maximal run of samples over which every one of the four strokes stays within a band of width
``tol_mm`` (max − min ≤ tol) and the payload is constant, lasting at least ``dwell_s`` (n samples last n·Δt). Its values are the means
over the run.

Window estimate: the identification model of ``twin.core.identify`` (its load variant,
s = M4⁻¹(x − arctan(Δr_other·cos(y)/L_other); r + δ̄ − c·M), which is M7 for δ̄ = Δr/2 and M = 0 up to M5's dropped
Δr²/4 term, < 0.0004 mm here) evaluated at the measured angles of each pose, one row per layer and pose (a record
has both layers' strokes at every pose), with Δr4, Δr5 free and the other parameters held: δ̄ tied to Δr/2 when
the identification was the paper's plain model (side 1 the datum), else at the identified δ̄; c at the identified
compliance, else at the twin's plant default; Levenberg–Marquardt
(``scipy.optimize.least_squares(method="lm")``), standard errors from σ̂² (JᵀJ)⁻¹ with σ̂² = SSE/(n − 2).
Each pose gives a roll row in which Δr4 acts through the coupling arctan(Δr4·cos(x4)/L4) and a pitch row in which
Δr5 does, so any two poses identify both (cond(JᵀJ) ≈ 3.6 on the identification protocol's poses, pitch-only or
roll-only alike); a change of an inclinometer bias looks the same as a change of Δr (both shift the angle the
coupling term explains).

Drift rule: an event when an estimate leaves [lo − drift_mm, hi + drift_mm], [lo, hi] the identified value's
95 % interval; the parameter re-arms when an estimate is back within [lo − drift_mm/2, hi + drift_mm/2].

New value of a drift (``locate_change``, ``estimate_after_change``): the window that trips the rule straddles the
change (k of its N poses are new, so it estimates ≈ old + (k/N)·Δ). The change point is located among the poses
of the detection window and the window before it (at most 2N poses, not across an earlier change): the split
c that minimises SSE(poses before c) + SSE(poses from c on) of two independent fits of the window model, with at
least ``MIN_SEGMENT_POSES`` poses on each side. The new value is the fit over the poses from c on (at most
``MAX_AFTER_POSES``, the latest), with its standard error; it is recomputed, and c relocated, at every new pose
until the parameter re-arms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import PITCH, ROLL, LayerGeometry
from .identify import IdentificationData
from .kinematics import coupling_rad, inverse_with_radius_mm


@dataclass(frozen=True)
class Pose:
    """One settled pose: sample range [first, last], times [s], mean strokes [mm] of the four cylinders (pitch 1,
    pitch 2, roll 1, roll 2), payload [kg], mean measured and predicted angles [rad]."""

    first: int
    last: int
    t_start_s: float
    t_end_s: float
    lengths_mm: tuple
    payload_kg: float
    pitch_measured_rad: float
    roll_measured_rad: float
    pitch_predicted_rad: float
    roll_predicted_rad: float

    @property
    def stroke_pitch_mm(self) -> float:
        return 0.5 * (self.lengths_mm[0] + self.lengths_mm[1])

    @property
    def stroke_roll_mm(self) -> float:
        return 0.5 * (self.lengths_mm[2] + self.lengths_mm[3])


def settled_segments(time_s, lengths_mm, payload_kg, tol_mm: float, dwell_s: float) -> list[tuple[int, int]]:
    """(first, last) sample indices of every settled run (see the module docstring)."""
    t = np.asarray(time_s, dtype=float)
    s = np.asarray(lengths_mm, dtype=float)
    m = np.asarray(payload_kg, dtype=float)
    n = len(t)
    step = float((t[-1] - t[0]) / (n - 1)) if n > 1 else 0.0
    out = []
    start = 0
    lo, hi = s[0].copy(), s[0].copy()
    for k in range(1, n + 1):
        if k < n:
            new_lo, new_hi = np.minimum(lo, s[k]), np.maximum(hi, s[k])
            if np.all(new_hi - new_lo <= tol_mm) and m[k] == m[start]:
                lo, hi = new_lo, new_hi
                continue
        if t[k - 1] - t[start] + step >= dwell_s - 1e-9:     # each sample stands for one interval
            out.append((start, k - 1))
        if k == n:
            break
        # the next run starts as early as the band allows (walking back from k, not into a settled run)
        j = k
        lo, hi = s[k].copy(), s[k].copy()
        floor = out[-1][1] + 1 if out else 0
        while j - 1 >= max(floor, start) and m[j - 1] == m[k]:
            cand_lo, cand_hi = np.minimum(lo, s[j - 1]), np.maximum(hi, s[j - 1])
            if not np.all(cand_hi - cand_lo <= tol_mm):
                break
            lo, hi, j = cand_lo, cand_hi, j - 1
        start = j
    return out


class SettledSegmenter:
    """``settled_segments`` one sample at a time (a record that is still being written): ``feed`` returns the
    settled runs that the new sample closes, ``finish`` the one the record's end closes. The same rule and
    operations as ``settled_segments`` with the sample interval ``step_s`` given (there: the record's mean
    interval); keeps only the samples of the current run."""

    def __init__(self, step_s: float, tol_mm: float, dwell_s: float):
        self.step_s, self.tol_mm, self.dwell_s = float(step_s), float(tol_mm), float(dwell_s)
        self.n = 0                   # samples fed
        self.start = 0
        self.floor = 0               # first sample after the last settled run
        self._base = 0               # global index of the first kept sample
        self._t, self._s, self._m = [], [], []
        self.lo = self.hi = None

    def _at(self, k):
        i = k - self._base
        return self._t[i], self._s[i], self._m[i]

    def feed(self, t: float, lengths_mm, payload_kg: float) -> list[tuple[int, int]]:
        s = np.asarray(lengths_mm, dtype=float)
        k = self.n
        self.n += 1
        self._t.append(float(t))
        self._s.append(s)
        self._m.append(float(payload_kg))
        if k == 0:
            self.lo, self.hi = s.copy(), s.copy()
            return []
        new_lo, new_hi = np.minimum(self.lo, s), np.maximum(self.hi, s)
        if np.all(new_hi - new_lo <= self.tol_mm) and payload_kg == self._at(self.start)[2]:
            self.lo, self.hi = new_lo, new_hi
            return []
        out = self._close(k - 1)
        # the next run starts as early as the band allows (walking back from k, not into a settled run)
        j = k
        lo, hi = s.copy(), s.copy()
        while j - 1 >= max(self.floor, self.start) and self._at(j - 1)[2] == payload_kg:
            cand_lo, cand_hi = np.minimum(lo, self._at(j - 1)[1]), np.maximum(hi, self._at(j - 1)[1])
            if not np.all(cand_hi - cand_lo <= self.tol_mm):
                break
            lo, hi, j = cand_lo, cand_hi, j - 1
        self.start, self.lo, self.hi = j, lo, hi
        drop = self.start - self._base
        if drop > 0:
            del self._t[:drop], self._s[:drop], self._m[:drop]
            self._base = self.start
        return out

    def _close(self, last: int) -> list[tuple[int, int]]:
        if self._at(last)[0] - self._at(self.start)[0] + self.step_s >= self.dwell_s - 1e-9:
            self.floor = last + 1
            return [(self.start, last)]
        return []

    def finish(self) -> list[tuple[int, int]]:
        return self._close(self.n - 1) if self.n else []


def poses_from_record(time_s, lengths_mm, payload_kg, pitch_measured_rad, roll_measured_rad, pitch_predicted_rad,
                      roll_predicted_rad, tol_mm: float, dwell_s: float) -> list[Pose]:
    out = []
    for a, b in settled_segments(time_s, lengths_mm, payload_kg, tol_mm, dwell_s):
        sl = slice(a, b + 1)
        out.append(Pose(a, b, float(time_s[a]), float(time_s[b]),
                        tuple(float(v) for v in np.mean(np.asarray(lengths_mm)[sl], axis=0)),
                        float(np.mean(payload_kg[sl])), float(np.mean(pitch_measured_rad[sl])),
                        float(np.mean(roll_measured_rad[sl])), float(np.mean(pitch_predicted_rad[sl])),
                        float(np.mean(roll_predicted_rad[sl]))))
    return out


def pose_rows(poses: list[Pose]) -> IdentificationData:
    """Two identification rows per pose (pitch: the pitch layer's mean stroke; roll: the roll layer's)."""
    layer, x4, y5, s, m = [], [], [], [], []
    for p in poses:
        for name, stroke in (("pitch", p.stroke_pitch_mm), ("roll", p.stroke_roll_mm)):
            layer.append(name)
            x4.append(p.pitch_measured_rad)
            y5.append(p.roll_measured_rad)
            s.append(stroke)
            m.append(p.payload_kg)
    x4, y5 = np.array(x4), np.array(y5)
    return IdentificationData(np.array(layer), x4, y5, x4, y5, np.array(s), np.array(m))


@dataclass
class WindowEstimate:
    delta_r_mm: np.ndarray      # (Δr4, Δr5)
    std_err_mm: np.ndarray
    sigma_mm: float
    condition_number: float
    n_rows: int

    @property
    def sse_mm2(self) -> float:
        """Sum of squared stroke residuals [mm²] (σ̂²·(n − 2))."""
        return self.sigma_mm ** 2 * (self.n_rows - 2)


def model_strokes_mm(delta_r_mm, data: IdentificationData, mean_delta_mm, compliance_mm_per_kg: float,
                     L4_mm: float, L5_mm: float, pitch: LayerGeometry = PITCH,
                     roll: LayerGeometry = ROLL) -> np.ndarray:
    """Model stroke of each row's layer: s = M4⁻¹(x − arctan(Δr_other·cos(y)/L_other); δ̄ − c·M) [mm] — the load
    model of ``twin.core.identify``. ``mean_delta_mm`` is (δ̄4, δ̄5), or None to tie δ̄ = Δr/2 (M7's radius, side 1
    the datum, as the paper's plain model)."""
    dr4, dr5 = delta_r_mm
    d4, d5 = (0.5 * dr4, 0.5 * dr5) if mean_delta_mm is None else mean_delta_mm
    x4, y5 = data.actual_pitch_rad, data.actual_roll_rad
    defl = compliance_mm_per_kg * data.payload_kg
    s4 = inverse_with_radius_mm(x4 - coupling_rad(dr5, y5, L5_mm), pitch, d4 - defl, check=False)
    s5 = inverse_with_radius_mm(y5 - coupling_rad(dr4, x4, L4_mm), roll, d5 - defl, check=False)
    return np.where(data.is_pitch, s4, s5)


def fit_side_differences(data: IdentificationData, mean_delta_mm, compliance_mm_per_kg: float,
                         L4_mm: float = PITCH.L_mm, L5_mm: float = ROLL.L_mm, start_mm=(0.0, 0.0),
                         pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL) -> WindowEstimate:
    """Δr4, Δr5 by Levenberg–Marquardt over ``model_strokes_mm`` (the other parameters held)."""
    if data.n_rows <= 2:
        raise ValueError(f"{data.n_rows} rows cannot identify Δr4 and Δr5")

    def resid(beta):
        return data.stroke_mm - model_strokes_mm(beta, data, mean_delta_mm, compliance_mm_per_kg, L4_mm, L5_mm,
                                                  pitch, roll)

    from scipy.optimize import least_squares   # here, not at import (see ``identify.t95``)

    sol = least_squares(resid, np.asarray(start_mm, dtype=float), method="lm")
    if not sol.success:
        raise ValueError(f"Levenberg-Marquardt did not converge: {sol.message}")
    r = resid(sol.x)
    jtj = sol.jac.T @ sol.jac
    sigma2 = float(np.sum(r**2) / (data.n_rows - 2))
    cov = sigma2 * np.linalg.inv(jtj)
    return WindowEstimate(sol.x.copy(), np.sqrt(np.diag(cov)), float(np.sqrt(sigma2)), float(np.linalg.cond(jtj)),
                          data.n_rows)


@dataclass
class DriftTracker:
    """Applies the drift rule to successive estimates of one parameter."""

    parameter: str
    reference_mm: float
    interval_mm: tuple
    drift_mm: float
    drifted: bool = False
    events: list = field(default_factory=list)

    def update(self, time_s: float, estimate_mm: float, pose_index: int) -> dict | None:
        lo, hi = self.interval_mm
        outside = estimate_mm < lo - self.drift_mm or estimate_mm > hi + self.drift_mm
        back = lo - 0.5 * self.drift_mm <= estimate_mm <= hi + 0.5 * self.drift_mm
        if outside and not self.drifted:
            self.drifted = True
            ev = {"time_s": float(time_s), "parameter": self.parameter, "from_mm": float(self.reference_mm),
                  "to_mm": float(estimate_mm), "pose": int(pose_index)}
            self.events.append(ev)
            return ev
        if back:
            self.drifted = False
        return None


#: poses on each side of a located change point (two poses: four rows for two parameters, an SSE and an se)
MIN_SEGMENT_POSES = 2
#: the new value uses at most this many of the latest poses after the change (bounded work per pose)
MAX_AFTER_POSES = 64


def locate_change(poses: list, fit, first: int, last: int, latest: int | None = None) -> int | None:
    """The change point c (an index into ``poses``, the first pose of the new state, at most ``latest``) in
    ``poses[first:last + 1]`` minimising SSE(fit(poses[first:c])) + SSE(fit(poses[c:last + 1])), each side at least
    ``MIN_SEGMENT_POSES`` poses; ``fit(list of poses) -> WindowEstimate``. None when the span is too short or no
    split can be fitted."""
    best, best_c = math.inf, None
    top = last + 1 - MIN_SEGMENT_POSES if latest is None else min(latest, last + 1 - MIN_SEGMENT_POSES)
    for c in range(first + MIN_SEGMENT_POSES, top + 1):
        try:
            sse = fit(poses[first:c]).sse_mm2 + fit(poses[c:last + 1]).sse_mm2
        except (ValueError, np.linalg.LinAlgError):
            continue
        if sse < best:
            best, best_c = sse, c
    return best_c


def estimate_after_change(poses: list, fit, change: int, last: int) -> tuple[WindowEstimate, int]:
    """The fit over the poses from ``change`` to ``last`` (the latest ``MAX_AFTER_POSES`` of them); returns the
    estimate and the index of the first pose used."""
    start = max(change, last + 1 - MAX_AFTER_POSES)
    return fit(poses[start:last + 1]), start
