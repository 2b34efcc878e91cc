"""A valve-controlled differential cylinder with its position loop (docs/model.md "Cylinder"), and its integrator.

State (SI units inside, mm at the interface): piston extension x [m] from the retracted end stop, velocity
v [m/s], chamber pressures p_a (cap side) and p_b (rod side) [Pa], spool position xv (−1..1, normalised).

Equations (one sub-step h of the linearly implicit Euler scheme below):
  u      = clip(e / e_sat, −1, 1),  e = length command − measured length   (P controller on the sensor;
           u = 0 while |e| < deadband: the in-position window that stops the limit cycle a zero-lap valve and a
           quantised sensor would otherwise keep up, ~0.1 mm/s creep, forever)
  xv'    = (u − xv) / τ_spool                                               (first-order spool, exact update)
  Q_a    = K·xv·√Δp_a,  Q_b = −K·xv·√Δp_b                                   (orifice flow per land,
           K = Q_n/√Δp_n; Δp across the open land: P→A, B→T for xv > 0; A→T, P→B for xv < 0)
  p_a'   = β/V_a·(Q_a − A_a v − Q_leak),  p_b' = β/V_b·(Q_b + A_b v + Q_leak),
           V_a = V_0 + A_a x,  V_b = V_0 + A_b (stroke − x),  Q_leak = C_leak (p_a − p_b)
  m v'   = p_a A_a − p_b A_b − F_load − c v − F_c tanh(v / v_s)
  end stops: x clamped to [0, stroke]; the velocity into a stop is set to zero (inelastic stop).
The signed square root is regularised below 0.05 MPa (laminar region) so that the pressure equations stay
smooth at zero pressure drop. Pressures are kept within [0, 1.5 p_s].

Pressure dynamics are the stiff part (hydraulic natural frequency ~70 Hz, the pressure–flow pole ~3000 1/s):
each chamber's pressure is updated linearly implicitly in its own pressure (p += h k (Q − A v)/(1 − h k ∂Q/∂p)),
the velocity semi-implicitly with the friction linearised (its slope F_c/v_s is stiff too), then the position
with the new velocity (symplectic). That is stable at one sub-step per 1 ms step (h·ω_h ≈ 0.4); the default
``max_substep_s`` still splits a 1 ms step in two for accuracy (README "Cylinder").
The integrator is scalar Python (``math``) on purpose: one cylinder is a handful of scalars, where numpy's
per-call overhead would dominate.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

_isfinite = math.isfinite   # a module global: one look-up, not two
_P_LAMINAR_PA = 5.0e4
_SQRT_LAMINAR = math.sqrt(_P_LAMINAR_PA)
_INV_SQRT_LAMINAR = 1.0 / math.sqrt(_P_LAMINAR_PA)
#: round half to even without a call: for |y| < 2**51, (y + 1.5·2**52) − 1.5·2**52 is the integer nearest y (ties
#: to even), as a float: bit for bit ``float(round(y))`` (``tests/test_inlined_steps.py`` checks it, −0.0 and ties
#: included); ``round`` costs ~0.1 µs a call and the sensor is read every sub-step
ROUND_MAGIC = 6755399441055744.0
ROUND_LIMIT = 2.0 ** 51


def quantised(value: float, quantum: float) -> float:
    """A Python float rounded to a multiple of ``quantum`` (ties to even; quantum 0 = not quantised), in the
    value's unit: ``round(value / quantum) * quantum`` bit for bit. The sensors' quantisation (the cylinder's
    displacement sensor here, the inclinometer in ``plant.quantise``)."""
    if quantum <= 0:
        return value
    y = value / quantum
    if -ROUND_LIMIT < y < ROUND_LIMIT:
        return ((y + ROUND_MAGIC) - ROUND_MAGIC) * quantum
    return round(y) * quantum


@dataclass(frozen=True)
class CylinderParams:
    """Parameters of one cylinder and its loop. Defaults: a realistic class for a 2.5 t cradle (not from the paper)."""

    length_min_mm: float = 155.1            # hinge-to-hinge length at the retracted end stop (pitch layer:
    length_max_mm: float = 204.8            # Table 1 limits ± END_STOP_MARGIN_MM); at the extended end stop
    length_start_mm: float = 180.0          # initial length
    bore_mm: float = 63.0
    rod_mm: float = 36.0
    supply_pressure_Pa: float = 16.0e6
    tank_pressure_Pa: float = 0.3e6
    valve_rated_flow_L_min: float = 20.0    # per land, at valve_rated_dp_Pa
    valve_rated_dp_Pa: float = 3.5e6
    spool_time_constant_s: float = 0.005
    bulk_modulus_Pa: float = 1.0e9
    dead_volume_L: float = 0.2              # per chamber, hoses included
    moving_mass_kg: float = 300.0
    viscous_friction_N_s_per_m: float = 5000.0
    coulomb_friction_N: float = 300.0
    coulomb_velocity_mm_s: float = 1.0      # tanh regularisation of the Coulomb friction
    error_saturation_mm: float = 2.0        # P controller saturates the valve at this position error
    deadband_mm: float = 0.01               # in-position window of the controller (one sensor quantum)
    leakage_m3_per_s_Pa: float = 0.0        # internal leakage across the piston (0 = none)
    sensor_quantum_mm: float = 0.01
    max_substep_s: float = 5.0e-4           # 2 sub-steps per 1 ms step (stable up to ~2e-3 s)

    def __post_init__(self) -> None:
        for key, value in asdict(self).items():
            if not math.isfinite(value):
                raise ValueError(f"{key} must be finite, got {value!r}")
        positive = ("bore_mm", "rod_mm", "supply_pressure_Pa", "valve_rated_flow_L_min", "valve_rated_dp_Pa",
                    "spool_time_constant_s", "bulk_modulus_Pa", "dead_volume_L", "moving_mass_kg",
                    "coulomb_velocity_mm_s", "error_saturation_mm", "max_substep_s", "length_min_mm")
        for key in positive:
            if getattr(self, key) <= 0:
                raise ValueError(f"{key} must be > 0, got {getattr(self, key)!r}")
        for key in ("viscous_friction_N_s_per_m", "coulomb_friction_N", "leakage_m3_per_s_Pa", "deadband_mm",
                    "sensor_quantum_mm", "tank_pressure_Pa"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be >= 0, got {getattr(self, key)!r}")
        if not self.length_min_mm < self.length_max_mm:
            raise ValueError(f"length_min_mm ({self.length_min_mm}) must be < length_max_mm ({self.length_max_mm})")
        if not self.length_min_mm <= self.length_start_mm <= self.length_max_mm:
            raise ValueError(f"length_start_mm {self.length_start_mm} is outside "
                             f"[{self.length_min_mm}, {self.length_max_mm}]")
        if not self.rod_mm < self.bore_mm:
            raise ValueError(f"rod_mm ({self.rod_mm}) must be < bore_mm ({self.bore_mm})")
        if not self.tank_pressure_Pa < self.supply_pressure_Pa:
            raise ValueError("tank_pressure_Pa must be < supply_pressure_Pa")

    @functools.cached_property   # frozen: computed once, kept in the instance __dict__
    def area_a_m2(self) -> float:
        return math.pi / 4.0 * (self.bore_mm * 1e-3) ** 2

    @functools.cached_property   # frozen: computed once, kept in the instance __dict__
    def area_b_m2(self) -> float:
        return math.pi / 4.0 * ((self.bore_mm * 1e-3) ** 2 - (self.rod_mm * 1e-3) ** 2)

    @functools.cached_property   # frozen: computed once, kept in the instance __dict__
    def stroke_m(self) -> float:
        return (self.length_max_mm - self.length_min_mm) * 1e-3


@dataclass
class CylinderState:
    """Dynamic state of one cylinder (SI units)."""

    x_m: float
    v_m_s: float
    p_a_Pa: float
    p_b_Pa: float
    spool: float

    def as_tuple(self) -> tuple:
        return (self.x_m, self.v_m_s, self.p_a_Pa, self.p_b_Pa, self.spool)


def initial_state(p: CylinderParams, load_N: float = 0.0) -> CylinderState:
    """At rest at ``length_start_mm`` with chamber pressures that hold ``load_N`` (spool closed).

    The pressures are chosen symmetric about the mid pressure so that the valve starts balanced:
    p_a A_a − p_b A_b = load.
    """
    x = (p.length_start_mm - p.length_min_mm) * 1e-3
    pm = 0.5 * (p.supply_pressure_Pa + p.tank_pressure_Pa)
    a, b = p.area_a_m2, p.area_b_m2
    d = (load_N - (a - b) * pm) / (a + b)
    pa = min(max(pm + d, 0.0), p.supply_pressure_Pa)
    pb = min(max(pm - d, 0.0), p.supply_pressure_Pa)
    return CylinderState(x, 0.0, pa, pb, 0.0)


def hydraulic_force_N(p: CylinderParams, s: CylinderState) -> float:
    return s.p_a_Pa * p.area_a_m2 - s.p_b_Pa * p.area_b_m2


def length_mm(p: CylinderParams, s: CylinderState) -> float:
    """Hinge-to-hinge length [mm]."""
    return p.length_min_mm + s.x_m * 1e3


def measured_extension_mm(p: CylinderParams, s: CylinderState, offset_mm: float = 0.0) -> float:
    """Displacement sensor: extension from the retracted stop, quantised to ``sensor_quantum_mm`` [mm]."""
    return quantised(s.x_m * 1e3 + offset_mm, p.sensor_quantum_mm)


def _constants(p: CylinderParams, dt_s: float) -> tuple:
    """Everything ``advance`` derives from the parameters and the step, computed once per (params, step) and kept
    on the (frozen) params object: hashing the 21-field dataclass for a cache lookup costs ~1 µs a call."""
    cached = p.__dict__.get("_advance_constants")
    if cached is not None and cached[0] == dt_s:
        return cached[1]
    consts = _compute_constants(p, dt_s)
    object.__setattr__(p, "_advance_constants", (dt_s, consts))
    return consts


def _compute_constants(p: CylinderParams, dt_s: float) -> tuple:
    n = max(1, math.ceil(dt_s / p.max_substep_s - 1e-9))
    h = dt_s / n
    return (n, h, p.area_a_m2, p.area_b_m2, p.tank_pressure_Pa,
            p.valve_rated_flow_L_min / 60000.0 / math.sqrt(p.valve_rated_dp_Pa), p.bulk_modulus_Pa,
            p.dead_volume_L * 1e-3, p.stroke_m, p.moving_mass_kg, p.viscous_friction_N_s_per_m,
            p.coulomb_friction_N, p.coulomb_velocity_mm_s * 1e-3, p.leakage_m3_per_s_Pa,
            math.exp(-h / p.spool_time_constant_s), 1.5 * p.supply_pressure_Pa, p.sensor_quantum_mm,
            p.length_min_mm, 1.0 / p.error_saturation_mm, p.deadband_mm)


def advance(p: CylinderParams, s: CylinderState, length_cmd_mm: float, load_N: float, dt_s: float,
            supply_scale: float = 1.0, sensor_offset_mm: float = 0.0) -> CylinderState:
    """Integrate the cylinder and its loop over ``dt_s`` with constant command and load; returns the new state.

    ``supply_scale`` scales the supply pressure (1 = nominal; a fault can drop it) and ``sensor_offset_mm`` is
    added to the displacement reading the controller sees (sensor drift).
    """
    old = s.as_tuple()
    new = advance_values(p, old, length_cmd_mm, load_N, dt_s, supply_scale, sensor_offset_mm)
    return s if new is old else CylinderState(*new)


def advance_values(p: CylinderParams, state: tuple, length_cmd_mm: float, load_N: float, dt_s: float,
                   supply_scale: float = 1.0, sensor_offset_mm: float = 0.0) -> tuple:
    """``advance`` on the state as the tuple (x_m, v_m_s, p_a_Pa, p_b_Pa, spool) (``CylinderState.as_tuple``); the
    FMU keeps its state this way (no dataclass built per step). ``state`` itself is returned when dt_s <= 0."""
    if not _isfinite(length_cmd_mm + load_N + dt_s) and not (_isfinite(length_cmd_mm) and _isfinite(load_N)
                                                            and _isfinite(dt_s)):   # (a finite sum: all finite)
        raise ValueError(f"non-finite input: length_cmd_mm={length_cmd_mm!r}, load_N={load_N!r}, dt={dt_s!r}")
    if dt_s <= 0:
        return state
    cached = p.__dict__.get("_advance_constants")
    consts = cached[1] if cached is not None and cached[0] == dt_s else _constants(p, dt_s)
    n, h, a, b, pt, k_valve, beta, v0, stroke, m, c, fc, vs, leak, spool_decay, p_max, q, lmin, inv_esat, deadband = \
        consts
    ps = p.supply_pressure_Pa * supply_scale
    sqrt, tanh = math.sqrt, math.tanh
    p_lam, sqrt_lam, inv_sqrt_lam = _P_LAMINAR_PA, _SQRT_LAMINAR, _INV_SQRT_LAMINAR
    magic, limit = ROUND_MAGIC, ROUND_LIMIT
    x, v, pa, pb, xv = state
    for _ in range(n):
        ext = x * 1e3 + sensor_offset_mm
        if q > 0:   # ``quantised`` inlined (read every sub-step)
            meas = ext / q
            meas = ((meas + magic) - magic) * q if -limit < meas < limit else round(meas) * q
        else:
            meas = ext
        e = length_cmd_mm - (lmin + meas)
        if -deadband < e < deadband:
            u = 0.0
        else:
            u = e * inv_esat
            u = 1.0 if u > 1.0 else (-1.0 if u < -1.0 else u)
        xv = u + (xv - u) * spool_decay
        kx = k_valve * xv
        if xv >= 0.0:
            da, db, kd = ps - pa, pb - pt, -kx
        else:
            da, db, kd = pa - pt, ps - pb, kx
        # orifice flow of both lands: sign(dp)·sqrt(|dp|), linear below the laminar pressure (continuous at the
        # joint), and its derivative; inlined, one sqrt each
        if da >= p_lam:
            sa = sqrt(da)
            dsa = 0.5 / sa
        elif da <= -p_lam:
            sa = sqrt(-da)
            dsa = 0.5 / sa
            sa = -sa
        else:
            sa = da / sqrt_lam
            dsa = inv_sqrt_lam
        if db >= p_lam:
            sb = sqrt(db)
            dsb = 0.5 / sb
        elif db <= -p_lam:
            sb = sqrt(-db)
            dsb = 0.5 / sb
            sb = -sb
        else:
            sb = db / sqrt_lam
            dsb = inv_sqrt_lam
        qa = kx * sa
        qb = -kx * sb
        dqa = kd * dsa
        dqb = kd * dsb
        ql = leak * (pa - pb)
        ka = beta / (v0 + a * x)
        kb = beta / (v0 + b * (stroke - x))
        # linearly implicit in each chamber's own pressure (the stiff pressure–flow pole):
        # pa += h·ka·(qa − a·v − ql) / (1 − h·ka·(dqa − leak)), h·ka computed once (the same product either way)
        hk = h * ka
        pa += hk * (qa - a * v - ql) / (1.0 - hk * (dqa - leak))
        hk = h * kb
        pb += hk * (qb + b * v + ql) / (1.0 - hk * (dqb - leak))
        pa = 0.0 if pa < 0.0 else (p_max if pa > p_max else pa)
        pb = 0.0 if pb < 0.0 else (p_max if pb > p_max else pb)
        # semi-implicit velocity: friction linearised about the old velocity
        th = tanh(v / vs)
        dfric = c + fc * (1.0 - th * th) / vs
        force = pa * a - pb * b - load_N - c * v - fc * th
        v += h * force / (m + h * dfric)
        x += h * v
        if x <= 0.0:
            x = 0.0
            if v < 0.0:
                v = 0.0
        elif x >= stroke:
            x = stroke
            if v > 0.0:
                v = 0.0
    return (x, v, pa, pb, xv)
