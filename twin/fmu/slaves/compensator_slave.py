"""Compensator.fmu: the error models as a controller (docs/fmus.md); a thin adapter over ``hltst_core.kinematics``.

Integer parameter ``mode``: 0 linear baseline (M8), 1 nominal inverse kinematics (M3), 2 compensated (M7),
3 extended (M7 plus the identified stroke zero offsets), 4 load_aware (beyond the paper): M7's coupling with the
loaded effective radius r + δ̄ − c·M̂, where M̂ is the payload estimated from the four cylinders' chamber pressures
(least squares over the gravity loads, updated only while every cylinder is at rest and the table is tilted by at
least ``estimate_min_angle_deg``; first-order filter) and c the identified support compliance.
Both cylinders of a layer get the same command.
A command beyond the stroke limits is clamped to them and reported once per target as an FMI warning.
"""
from hltst_core.geometry import PITCH, ROLL
import math

from hltst_core.kinematics import (compensated_inverse_mm, coupling_rad, inverse_mm, linear_fit, linear_inverse_mm,
                                   load_aware_inverse_mm)
from hltst_core.plant import payload_from_forces_kg
from hltst_fmu_base import INPUT, OUTPUT, PARAM, HltstSlave, add_geometry, check_finite, geometry_from
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

MODES = {0: "linear", 1: "nominal", 2: "compensated", 3: "extended", 4: "load_aware"}
CYLINDERS = (("pitch", 1), ("pitch", 2), ("roll", 1), ("roll", 2))


class Compensator(HltstSlave):
    description = "HLTST inverse kinematics controller: linear baseline, nominal, compensated or extended model"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=0.001)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        add_geometry(self, end_stops=True)
        self.add("L4_mm", PITCH.L_mm, PARAM, "mm", "groove spacing of the pitch layer")
        self.add("L5_mm", ROLL.L_mm, PARAM, "mm", "groove spacing of the roll layer")
        self.add("delta_r4_mm", 0.0, PARAM, "mm", "identified side difference Δr4 = δ42 − δ41")
        self.add("delta_r5_mm", 0.0, PARAM, "mm", "identified side difference Δr5 = δ52 − δ51")
        self.add("offset_stroke4_mm", 0.0, PARAM, "mm", "identified stroke zero offset, pitch (mode 3)")
        self.add("offset_stroke5_mm", 0.0, PARAM, "mm", "identified stroke zero offset, roll (mode 3)")
        self.add("mean_delta4_mm", 0.0, PARAM, "mm", "identified mean contour error of the pitch layer (mode 4)")
        self.add("mean_delta5_mm", 0.0, PARAM, "mm", "identified mean contour error of the roll layer (mode 4)")
        self.add("compliance_mm_per_kg", 0.0, PARAM, "mm/kg", "identified support deflection per kg payload (mode 4)")
        self.add("bore_mm", 63.0, PARAM, "mm", "cylinder bore, for the force from the chamber pressures (mode 4)")
        self.add("rod_mm", 36.0, PARAM, "mm", "cylinder rod diameter (mode 4)")
        self.add("payload_prior_kg", 0.0, PARAM, "kg", "payload estimate before the first observation (mode 4)")
        self.add("estimate_time_constant_s", 0.2, PARAM, "s", "time constant of the payload estimate's filter")
        self.add("estimate_min_angle_deg", 0.5, PARAM, "deg", "tilt below which the payload is not observable")
        self.add("mode", 0, PARAM, None,   # the default is HLTST.ssp's (its parameter set), the uncompensated baseline
                 "0 linear baseline (M8), 1 nominal (M3), 2 compensated (M7), 3 extended, 4 load_aware", integer=True)
        self.add("target_pitch_rad", 0.0, INPUT, "rad", "target pitch angle")
        self.add("target_roll_rad", 0.0, INPUT, "rad", "target roll angle")
        for layer in ("pitch", "roll"):
            for side in (1, 2):
                self.add(f"cmd_{layer}_side{side}_mm", 180.0 if layer == "pitch" else 155.0, OUTPUT, "mm",
                         f"length command of the {layer} cylinder on side {side}")
        self.add("predicted_coupling_pitch_rad", 0.0, OUTPUT, "rad",
                 "coupling the model predicts into pitch, arctan(Δr5·cos(roll)/L5)")
        self.add("predicted_coupling_roll_rad", 0.0, OUTPUT, "rad",
                 "coupling the model predicts into roll, arctan(Δr4·cos(pitch)/L4)")
        for layer, side in CYLINDERS:
            for ch in ("a", "b"):
                self.add(f"p_{ch}_{layer}_side{side}_Pa", 0.0, INPUT, "Pa",
                         f"chamber {ch.upper()} pressure of the {layer} cylinder on side {side} (mode 4)")
            self.add(f"velocity_{layer}_side{side}_mm_s", 0.0, INPUT, "mm/s",
                     f"rod velocity of the {layer} cylinder on side {side} (mode 4: estimate only at rest)")
        self.add("payload_estimate_kg", 0.0, OUTPUT, "kg", "payload estimated from the chamber pressures (mode 4)")
        self.add_fault_port()
        self._last_clamped = None
        self._last_inputs = None   # inputs of the outputs now published (a step with the same ones skips the math)

    def hidden_state(self):
        return {"last_clamped": None if self._last_clamped is None else list(self._last_clamped)}

    def restore_hidden(self, state):
        self._last_inputs = None   # the restored outputs belong to the restored inputs: recompute next step
        last = state.get("last_clamped")   # a clamped target is reported once, also across a restore
        self._last_clamped = None if last is None else tuple(float(v) for v in last)

    def derive(self):
        if int(self.mode) not in MODES:
            raise ValueError(f"parameter mode must be one of {sorted(MODES)}, got {self.mode!r}")
        self._geom = geometry_from(self)
        self._fits = tuple(linear_fit(g) for g in self._geom)
        self._area_a = math.pi / 4.0 * (self.bore_mm * 1e-3) ** 2
        self._area_b = math.pi / 4.0 * ((self.bore_mm * 1e-3) ** 2 - (self.rod_mm * 1e-3) ** 2)

    def setup(self):
        self.derive()
        self.payload_estimate_kg = float(self.payload_prior_kg)
        self._update()

    def step(self, t, dt):
        if int(self.mode) == 4:
            self._estimate_payload(dt)
        self._update()

    def _estimate_payload(self, dt):
        """Update M̂ from the chamber pressures while every cylinder rests and the table is tilted."""
        if any(abs(getattr(self, f"velocity_{l}_side{s}_mm_s")) > 0.05 for l, s in CYLINDERS):
            return
        x4, y5 = self.target_pitch_rad, self.target_roll_rad
        if max(abs(x4), abs(y5)) < math.radians(self.estimate_min_angle_deg):
            return
        forces, angles, lengths, geoms = [], [], [], []
        for layer, side in CYLINDERS:
            forces.append(getattr(self, f"p_a_{layer}_side{side}_Pa") * self._area_a
                          - getattr(self, f"p_b_{layer}_side{side}_Pa") * self._area_b)
            angles.append(x4 if layer == "pitch" else y5)
            lengths.append(getattr(self, f"cmd_{layer}_side{side}_mm"))
            geoms.append(self._geom[0] if layer == "pitch" else self._geom[1])
        m_raw, _ = payload_from_forces_kg(forces, angles, lengths, geoms)
        alpha = 1.0 - math.exp(-dt / self.estimate_time_constant_s)
        self.payload_estimate_kg += (max(m_raw, 0.0) - self.payload_estimate_kg) * alpha

    def _update(self):
        x4, y5 = self.target_pitch_rad, self.target_roll_rad
        mode = int(self.mode)
        key = (x4, y5, self.payload_estimate_kg if mode == 4 else 0.0)
        if key == self._last_inputs:  # outputs depend on these only (NaN never equals: the check below runs)
            return
        check_finite(target_pitch_rad=x4, target_roll_rad=y5)
        pitch_g, roll_g = self._geom
        if mode == 0:
            s4 = linear_inverse_mm(x4, self._fits[0], pitch_g, check=False)
            s5 = linear_inverse_mm(y5, self._fits[1], roll_g, check=False)
        elif mode == 1:
            s4 = inverse_mm(x4, pitch_g, check=False)
            s5 = inverse_mm(y5, roll_g, check=False)
        elif mode == 4:
            d = self.compliance_mm_per_kg * self.payload_estimate_kg
            s4, s5 = load_aware_inverse_mm(x4, y5, self.delta_r4_mm, self.delta_r5_mm, self.mean_delta4_mm,
                                           self.mean_delta5_mm, d, self.L4_mm, self.L5_mm, pitch_g, roll_g,
                                           check=False)
        else:
            s4, s5 = compensated_inverse_mm(x4, y5, self.delta_r4_mm, self.delta_r5_mm, self.L4_mm, self.L5_mm,
                                            pitch_g, roll_g, check=False)
            if mode == 3:
                s4, s5 = s4 + self.offset_stroke4_mm, s5 + self.offset_stroke5_mm
        s4 = self._clamp(float(s4), pitch_g, x4, y5)
        s5 = self._clamp(float(s5), roll_g, x4, y5)
        self.cmd_pitch_side1_mm = self.cmd_pitch_side2_mm = s4
        self.cmd_roll_side1_mm = self.cmd_roll_side2_mm = s5
        if mode >= 2:
            self.predicted_coupling_pitch_rad = coupling_rad(self.delta_r5_mm, y5, self.L5_mm)
            self.predicted_coupling_roll_rad = coupling_rad(self.delta_r4_mm, x4, self.L4_mm)
        else:
            self.predicted_coupling_pitch_rad = self.predicted_coupling_roll_rad = 0.0
        self._last_inputs = key

    def _clamp(self, s, geom, x4, y5):
        lo, hi = geom.end_stop_min_mm, geom.end_stop_max_mm
        if lo <= s <= hi:
            return s
        if self._last_clamped != (x4, y5):
            self._last_clamped = (x4, y5)
            self.log(f"{self.instance_name}: target ({x4:.6f}, {y5:.6f}) rad needs a {geom.name} stroke of "
                     f"{s:.3f} mm, beyond the end stops [{lo}, {hi}] mm: clamped", Fmi2Status.warning)
        return min(max(s, lo), hi)
