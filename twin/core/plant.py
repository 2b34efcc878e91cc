"""The twin's truth (docs/model.md "Plant"): table pose from the four cylinder lengths, payload loads, sensors.

Pure numpy. Used by the SwingTable FMU slave and by the Monte Carlo tolerance analysis.

Model (all documented in the README, section "Plant"):

- Each layer's angle is M2 of the mean of its two cylinder lengths with the effective radius
  r + (δ1 + δ2)/2 − d, plus the coupling of the other layer:
  pitch = M2_4(s̄4) + arctan(Δr5·cos(roll)/L5), roll = M2_5(s̄5) + arctan(Δr4·cos(pitch)/L4),
  Δr = δ2 − δ1 per layer; solved together by fixed-point iteration (contraction ~ Δr/L ≈ 1e-3).
- d is the radial deflection of a pulley support under the payload: both layers carry the whole
  payload M, split evenly over 2 sides × ``pulleys_per_side`` pulleys, d = M g / (2 n k_c).
  The stroke sensor cannot see d.
- Cylinder load: each cylinder carries half of its layer's gravity torque M·g·l·sin(angle) over its
  moment arm about O, r·m·sin(angle + θ_m)/s. The table hangs from its groove centre like a pendulum, so
  the torque restores it to 0: positive force = pushing the rod in (opposing extension).
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import G_M_PER_S2, PITCH, ROLL, LayerGeometry, PlantParams
from .hydraulics import quantised
from .kinematics import coupling_rad, forward_rad, forward_scalar_rad, theta_m_rad

_MAX_ITER = 50
_TOL_RAD = 1e-15


def contact_deflection_mm(payload_kg, params: PlantParams):
    """Radial deflection d of one pulley support under the payload: d = M g / (2 n k_c) [mm]."""
    if type(payload_kg) is float or type(payload_kg) is int:
        return payload_kg * G_M_PER_S2 / (2.0 * params.pulleys_per_side) / params.contact_stiffness_N_per_mm
    force_N = np.asarray(payload_kg, dtype=float) * G_M_PER_S2 / (2.0 * params.pulleys_per_side)
    out = force_N / params.contact_stiffness_N_per_mm
    return out if out.ndim else float(out)


def solve_pose_rad(s4_mm, s5_mm, radius_offset4_mm, radius_offset5_mm, delta_r4_mm, delta_r5_mm,
                   L4_mm: float, L5_mm: float, pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL):
    """Fixed point of the coupled pose equations, elementwise over broadcast arrays [rad].

    pitch = M2_4(s4; r4 + offset4) + arctan(Δr5·cos(roll)/L5)
    roll  = M2_5(s5; r5 + offset5) + arctan(Δr4·cos(pitch)/L4)
    ``s4_mm``/``s5_mm`` are the mean lengths of each layer's two cylinders.
    """
    x4 = forward_rad(s4_mm, pitch, radius_offset4_mm)
    y5 = forward_rad(s5_mm, roll, radius_offset5_mm)
    if (type(x4) is float and type(y5) is float and type(delta_r4_mm) is float and type(delta_r5_mm) is float
            and type(L4_mm) is float and type(L5_mm) is float):
        return _solve_scalar(x4, y5, delta_r4_mm, delta_r5_mm, L4_mm, L5_mm)
    p, r = x4, y5
    for _ in range(_MAX_ITER):
        p_new = x4 + coupling_rad(delta_r5_mm, r, L5_mm)
        r_new = y5 + coupling_rad(delta_r4_mm, p_new, L4_mm)
        done = _largest_change(p_new, p) <= _TOL_RAD and _largest_change(r_new, r) <= _TOL_RAD
        p, r = p_new, r_new
        if done:
            break
    if np.ndim(p) == 0 and np.ndim(r) == 0:
        return float(p), float(r)
    return np.asarray(p), np.asarray(r)


def _solve_scalar(x4: float, y5: float, dr4: float, dr5: float, L4: float, L5: float) -> tuple[float, float]:
    """``solve_pose_rad``'s iteration for Python floats with ``math`` inlined (same operations, same stop)."""
    atan, cos = math.atan, math.cos
    p, r = x4, y5
    for _ in range(_MAX_ITER):
        p_new = x4 + atan(dr5 * cos(r) / L5)
        r_new = y5 + atan(dr4 * cos(p_new) / L4)
        done = abs(p_new - p) <= _TOL_RAD and abs(r_new - r) <= _TOL_RAD
        p, r = p_new, r_new
        if done:
            break
    return p, r


def _largest_change(new, old) -> float:
    """max |new − old| (plain ``abs`` for Python floats: one FMU step solves scalars)."""
    if type(new) is float and type(old) is float:
        return abs(new - old)
    return float(np.max(np.abs(np.asarray(new) - old)))


def pose_rad(len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm, len_roll_side2_mm,
             params: PlantParams, payload_kg=0.0, pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL):
    """True (pitch, roll) [rad] of the table from the four actual cylinder lengths [mm] (docs/model.md "Plant")."""
    d = contact_deflection_mm(payload_kg, params)
    if (type(len_pitch_side1_mm) is float and type(len_pitch_side2_mm) is float and type(len_roll_side1_mm) is float
            and type(len_roll_side2_mm) is float and type(d) is float):
        # one FMU step: the same operations as below with the dispatch of the array path left out
        off4 = 0.5 * (params.delta_pitch_side1_mm + params.delta_pitch_side2_mm) - d
        off5 = 0.5 * (params.delta_roll_side1_mm + params.delta_roll_side2_mm) - d
        x4 = forward_scalar_rad(0.5 * (len_pitch_side1_mm + len_pitch_side2_mm), pitch, off4)
        y5 = forward_scalar_rad(0.5 * (len_roll_side1_mm + len_roll_side2_mm), roll, off5)
        dr4, dr5, L4, L5 = params.delta_r4_mm, params.delta_r5_mm, params.L4_mm, params.L5_mm
        if type(dr4) is float and type(dr5) is float and type(L4) is float and type(L5) is float:
            return _solve_scalar(x4, y5, dr4, dr5, L4, L5)
        s4 = 0.5 * (len_pitch_side1_mm + len_pitch_side2_mm)
        s5 = 0.5 * (len_roll_side1_mm + len_roll_side2_mm)
    elif (type(len_pitch_side1_mm) is float and type(len_pitch_side2_mm) is float
            and type(len_roll_side1_mm) is float and type(len_roll_side2_mm) is float):
        s4 = 0.5 * (len_pitch_side1_mm + len_pitch_side2_mm)
        s5 = 0.5 * (len_roll_side1_mm + len_roll_side2_mm)
    else:
        s4 = 0.5 * (np.asarray(len_pitch_side1_mm, float) + np.asarray(len_pitch_side2_mm, float))
        s5 = 0.5 * (np.asarray(len_roll_side1_mm, float) + np.asarray(len_roll_side2_mm, float))
    off4 = 0.5 * (params.delta_pitch_side1_mm + params.delta_pitch_side2_mm) - d
    off5 = 0.5 * (params.delta_roll_side1_mm + params.delta_roll_side2_mm) - d
    return solve_pose_rad(s4, s5, off4, off5, params.delta_r4_mm, params.delta_r5_mm,
                          params.L4_mm, params.L5_mm, pitch, roll)


def cylinder_force_N(angle_rad, length_mm, payload_kg, geom: LayerGeometry):
    """Load on one cylinder of a layer: ½ · M g l sin(x) / (r m sin(x + θ_m) / s) [N].

    Positive pushes the rod in. ``length_mm`` is the cylinder's hinge-to-hinge length s.
    """
    if type(angle_rad) is float and type(length_mm) is float and type(payload_kg) is float:
        arm = geom.r_mm * geom.m_mm * math.sin(angle_rad + theta_m_rad(geom)) / length_mm
        return 0.5 * payload_kg * G_M_PER_S2 * geom.l_mm * math.sin(angle_rad) / arm
    x = np.asarray(angle_rad, dtype=float)
    arm_mm = geom.r_mm * geom.m_mm * np.sin(x + theta_m_rad(geom)) / np.asarray(length_mm, dtype=float)
    out = 0.5 * np.asarray(payload_kg, float) * G_M_PER_S2 * geom.l_mm * np.sin(x) / arm_mm
    return out if out.ndim else float(out)


def layer_forces_N(angle_rad: float, length1_mm: float, length2_mm: float, payload_kg: float,
                   geom: LayerGeometry) -> tuple[float, float]:
    """``cylinder_force_N`` of a layer's two cylinders (Python floats), the angle's sines computed once [N]."""
    num = 0.5 * payload_kg * G_M_PER_S2 * geom.l_mm * math.sin(angle_rad)
    rms = geom.r_mm * geom.m_mm * math.sin(angle_rad + theta_m_rad(geom))
    return num / (rms / length1_mm), num / (rms / length2_mm)


def table_outputs_scalar(len_pitch_side1_mm: float, len_pitch_side2_mm: float, len_roll_side1_mm: float,
                         len_roll_side2_mm: float, payload_kg: float, params: PlantParams,
                         pitch: LayerGeometry = PITCH, roll: LayerGeometry = ROLL) -> tuple:
    """One FMU step of the plant for Python floats: (pitch_rad, roll_rad, force_pitch_side1_N,
    force_pitch_side2_N, force_roll_side1_N, force_roll_side2_N, contact_deflection_mm).

    The same floating-point operations, in the same order, as ``pose_rad``, ``layer_forces_N`` (both layers) and
    ``contact_deflection_mm`` (a test compares them bit for bit), in one call: a step of the SwingTable FMU makes
    a dozen nested calls otherwise. A length or payload that is not finite, or a stroke no triangle reaches,
    goes to ``forward_rad`` for its error.
    """
    g = G_M_PER_S2
    d = payload_kg * g / (2.0 * params.pulleys_per_side) / params.contact_stiffness_N_per_mm
    acos, sin = math.acos, math.sin
    # M2 of each layer's mean length with the effective radius r + (δ1 + δ2)/2 − d (``forward_scalar_rad``)
    s4 = 0.5 * (len_pitch_side1_mm + len_pitch_side2_mm)
    off4 = 0.5 * (params.delta_pitch_side1_mm + params.delta_pitch_side2_mm) - d
    r, m = pitch.r_mm + off4, pitch.m_mm
    arg = (r * r + m * m - s4 * s4) / (2.0 * r * m)
    if not -1.0 <= arg <= 1.0:   # also NaN: the composed functions raise the error that names the stroke
        return _table_outputs_composed(len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm,
                                       len_roll_side2_mm, payload_kg, params, pitch, roll)
    theta4 = theta_m_rad(pitch)
    x4 = acos(arg) - theta4
    s5 = 0.5 * (len_roll_side1_mm + len_roll_side2_mm)
    off5 = 0.5 * (params.delta_roll_side1_mm + params.delta_roll_side2_mm) - d
    r, m = roll.r_mm + off5, roll.m_mm
    arg = (r * r + m * m - s5 * s5) / (2.0 * r * m)
    if not -1.0 <= arg <= 1.0:
        return _table_outputs_composed(len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm,
                                       len_roll_side2_mm, payload_kg, params, pitch, roll)
    theta5 = theta_m_rad(roll)
    y5 = acos(arg) - theta5
    p, q = _solve_scalar(x4, y5, params.delta_r4_mm, params.delta_r5_mm, params.L4_mm, params.L5_mm)   # coupled
    # the cylinder loads (``layer_forces_N``)
    num = 0.5 * payload_kg * g * pitch.l_mm * sin(p)
    rms = pitch.r_mm * pitch.m_mm * sin(p + theta4)
    f41, f42 = num / (rms / len_pitch_side1_mm), num / (rms / len_pitch_side2_mm)
    num = 0.5 * payload_kg * g * roll.l_mm * sin(q)
    rms = roll.r_mm * roll.m_mm * sin(q + theta5)
    return p, q, f41, f42, num / (rms / len_roll_side1_mm), num / (rms / len_roll_side2_mm), d


def _table_outputs_composed(l41, l42, l51, l52, payload_kg, params, pitch, roll) -> tuple:
    """``table_outputs_scalar`` from the functions it inlines (its path for values they refuse)."""
    p, q = pose_rad(l41, l42, l51, l52, params, payload_kg, pitch, roll)
    return (p, q, *layer_forces_N(p, l41, l42, payload_kg, pitch), *layer_forces_N(q, l51, l52, payload_kg, roll),
            contact_deflection_mm(payload_kg, params))


def quantise(value, quantum):
    """Round to the sensor quantum (quantum 0 = no quantisation)."""
    if quantum <= 0:
        return value
    if type(value) is float:
        return quantised(value, quantum)
    out = np.round(np.asarray(value, dtype=float) / quantum) * quantum
    return out if out.ndim else float(out)


def inclinometer_rad(true_rad, bias_deg, noise_deg, quantum_deg):
    """Inclinometer reading: true angle + bias + noise sample, quantised to ``quantum_deg`` [rad]."""
    if type(true_rad) is float and type(noise_deg) is float:
        return math.radians(quantise(math.degrees(true_rad) + bias_deg + noise_deg, quantum_deg))
    reading_deg = np.degrees(np.asarray(true_rad, dtype=float)) + bias_deg + np.asarray(noise_deg, float)
    out = np.radians(quantise(reading_deg, quantum_deg))
    return out if np.ndim(out) else float(out)


def inclinometer_pair_rad(pitch_rad: float, roll_rad: float, noise_pitch: float, noise_roll: float,
                          params: PlantParams) -> tuple[float, float]:
    """``inclinometer_rad`` of both axes for Python floats [rad]; the noise samples are standard normal (scaled
    by ``incl_noise_deg`` here). The same operations as the two calls (a test compares them bit for bit)."""
    q, sd = params.incl_quantum_deg, params.incl_noise_deg
    degrees, radians = math.degrees, math.radians
    a = degrees(pitch_rad) + params.incl_bias_pitch_deg + noise_pitch * sd
    b = degrees(roll_rad) + params.incl_bias_roll_deg + noise_roll * sd
    return radians(quantised(a, q)), radians(quantised(b, q))


def payload_from_forces_kg(forces_N, angles_rad, lengths_mm, geoms) -> tuple[float, float]:
    """Least-squares payload from cylinder loads: F_i = M · c_i with c_i = cylinder_force_N(angle_i, s_i, 1 kg).

    Returns (M̂ [kg], Σ c_i² [N²/kg²]); the second tells how observable M is (0 when the table is level: the
    cylinders carry no gravity torque there).
    """
    num = den = 0.0
    for f, x, s, g in zip(forces_N, angles_rad, lengths_mm, geoms):
        c = cylinder_force_N(float(x), float(s), 1.0, g)
        num += c * float(f)
        den += c * c
    return (num / den if den > 0 else 0.0), den


def rated_cylinder_load_N(pitch: LayerGeometry, roll: LayerGeometry, payload_kg: float, limit_rad: float,
                          points: int = 201) -> float:
    """Largest |gravity load| on one cylinder over the working range ±limit_rad at ``payload_kg`` (either layer,
    ``cylinder_force_N`` on the nominal strokes) [N]: the design load of the sizing rule."""
    from .kinematics import inverse_mm

    x = np.linspace(-limit_rad, limit_rad, points)
    worst = 0.0
    for g in (pitch, roll):
        s = inverse_mm(x, g, check=False)
        worst = max(worst, float(np.max(np.abs(cylinder_force_N(x, s, payload_kg, g)))))
    return worst


def cylinder_capacity_N(p) -> float:
    """Force a cylinder (``CylinderParams``) holds in either direction at the working pressure, two thirds of the
    supply–tank difference (a valve-controlled drive's load pressure at its best power transfer), on its smaller
    (rod-side) area [N]."""
    return 2.0 / 3.0 * (p.supply_pressure_Pa - p.tank_pressure_Pa) * p.area_b_m2


def sized_cylinder(base, pitch: LayerGeometry, roll: LayerGeometry, payload_kg: float, limit_rad: float,
                   margin: float = 2.0):
    """``base`` (``CylinderParams``) when it holds ``margin`` × the rated design load (``rated_cylinder_load_N``)
    at the working pressure (``cylinder_capacity_N``), else the same cylinder scaled in area: bore (rounded up to
    a whole mm) and rod by √k, and with the area k× the valve's rated flow, the dead volume, the moving mass and
    both frictions, so that speeds and the hydraulic natural frequency stay those of ``base``."""
    from dataclasses import replace

    need = margin * rated_cylinder_load_N(pitch, roll, payload_kg, limit_rad)
    have = cylinder_capacity_N(base)
    if have >= need:
        return base
    bore = math.ceil(base.bore_mm * math.sqrt(need / have))
    k = (bore / base.bore_mm) ** 2
    return replace(base, bore_mm=float(bore), rod_mm=base.rod_mm * bore / base.bore_mm,
                   valve_rated_flow_L_min=base.valve_rated_flow_L_min * k, dead_volume_L=base.dead_volume_L * k,
                   moving_mass_kg=base.moving_mass_kg * k,
                   viscous_friction_N_s_per_m=base.viscous_friction_N_s_per_m * k,
                   coulomb_friction_N=base.coulomb_friction_N * k)
