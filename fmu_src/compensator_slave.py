"""Compensator.fmu: the error models as a controller (SPEC §7); a thin adapter over ``hltst_core.kinematics``.

Integer parameter ``mode``: 0 linear baseline (M8), 1 nominal inverse kinematics (M3), 2 compensated (M7),
3 extended (M7 plus the identified stroke zero offsets). Both cylinders of a layer get the same command.
A command beyond the stroke limits is clamped to them and reported once per target as an FMI warning.
"""
from hltst_core.geometry import PITCH, ROLL, END_STOP_MARGIN_MM
from hltst_core.kinematics import compensated_inverse_mm, coupling_rad, inverse_mm, linear_fit, linear_inverse_mm
from hltst_fmu_base import INPUT, OUTPUT, PARAM, HltstSlave, add_geometry, check_finite, geometry_from
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

MODES = {0: "linear", 1: "nominal", 2: "compensated", 3: "extended"}


class Compensator(HltstSlave):
    description = "HLTST inverse kinematics controller: linear baseline, nominal, compensated or extended model"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=0.001)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        add_geometry(self)
        self.add("L4_mm", PITCH.L_mm, PARAM, "mm", "groove spacing of the pitch layer")
        self.add("L5_mm", ROLL.L_mm, PARAM, "mm", "groove spacing of the roll layer")
        self.add("delta_r4_mm", 0.0, PARAM, "mm", "identified side difference Δr4 = δ42 − δ41")
        self.add("delta_r5_mm", 0.0, PARAM, "mm", "identified side difference Δr5 = δ52 − δ51")
        self.add("offset_stroke4_mm", 0.0, PARAM, "mm", "identified stroke zero offset, pitch (mode 3)")
        self.add("offset_stroke5_mm", 0.0, PARAM, "mm", "identified stroke zero offset, roll (mode 3)")
        self.add("mode", 2, PARAM, None, "0 linear baseline (M8), 1 nominal (M3), 2 compensated (M7), 3 extended",
                 integer=True)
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
        self._last_clamped = None

    def setup(self):
        if int(self.mode) not in MODES:
            raise ValueError(f"parameter mode must be one of {sorted(MODES)}, got {self.mode!r}")
        self._geom = geometry_from(self)
        self._fits = tuple(linear_fit(g) for g in self._geom)
        self._update()

    def step(self, t, dt):
        self._update()

    def _update(self):
        x4, y5 = self.target_pitch_rad, self.target_roll_rad
        check_finite(target_pitch_rad=x4, target_roll_rad=y5)
        pitch_g, roll_g = self._geom
        mode = int(self.mode)
        if mode == 0:
            s4 = linear_inverse_mm(x4, self._fits[0], pitch_g, check=False)
            s5 = linear_inverse_mm(y5, self._fits[1], roll_g, check=False)
        elif mode == 1:
            s4 = inverse_mm(x4, pitch_g, check=False)
            s5 = inverse_mm(y5, roll_g, check=False)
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

    def _clamp(self, s, geom, x4, y5):
        lo, hi = geom.s_min_mm - END_STOP_MARGIN_MM, geom.s_max_mm + END_STOP_MARGIN_MM
        if lo <= s <= hi:
            return s
        if self._last_clamped != (x4, y5):
            self._last_clamped = (x4, y5)
            self.log(f"{self.instance_name}: target ({x4:.6f}, {y5:.6f}) rad needs a {geom.name} stroke of "
                     f"{s:.3f} mm, beyond [{geom.s_min_mm}, {geom.s_max_mm}] mm: clamped", Fmi2Status.warning)
        return min(max(s, lo), hi)
