"""The controller modes of the Compensator FMU and their commands in the core model.

``CONTROLLERS`` maps each mode name to the Compensator FMU's Integer parameter ``mode``; ``Controller`` is a mode
with its identified parameters [mm, mm/kg]: its cylinder commands on a table (the FMU's equations, from
``kinematics``), the check of targets against the working range and the end stops before a run, and the FMU
parameters a session sets. Lengths in mm, angles in rad. Not one of the modules copied into the FMUs
(``twin.fmu.common.CORE_MODULES``): the FMU computes its commands itself.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .geometry import PAPER_TABLE, PlantParams, TableSpec
from .kinematics import (check_stroke_range, compensated_inverse_mm, inverse_mm, linear_fit, linear_inverse_mm,
                         load_aware_inverse_mm)

#: controller mode name -> the Compensator FMU's ``mode`` parameter
CONTROLLERS = {"linear": 0, "nominal": 1, "compensated": 2, "extended": 3, "load_aware": 4}


@dataclass
class Controller:
    """A controller mode with its identified parameters."""

    mode: str = "linear"
    delta_r4_mm: float = 0.0
    delta_r5_mm: float = 0.0
    offset_stroke4_mm: float = 0.0
    offset_stroke5_mm: float = 0.0
    mean_delta4_mm: float = 0.0
    mean_delta5_mm: float = 0.0
    compliance_mm_per_kg: float = 0.0

    @classmethod
    def from_section(cls, mode: str, section: dict) -> "Controller":
        """From a scenario's [controller] section (its mode replaced by ``mode``)."""
        return cls(mode, **{k: float(v) for k, v in section.items() if k != "mode"})

    def commands_mm(self, pitch_rad, roll_rad, plant: PlantParams, payload_kg: float = 0.0,
                    table: TableSpec = PAPER_TABLE) -> tuple:
        """Core model of the Compensator FMU's command for a target on ``table`` with the plant ``plant`` (whose
        groove spacings the controller uses), to check targets before running."""
        p, r = table.pitch, table.roll
        L4, L5 = plant.L4_mm, plant.L5_mm
        if self.mode == "load_aware":
            return load_aware_inverse_mm(pitch_rad, roll_rad, self.delta_r4_mm, self.delta_r5_mm, self.mean_delta4_mm,
                                         self.mean_delta5_mm, self.compliance_mm_per_kg * payload_kg, L4, L5,
                                         p, r, check=False)
        if self.mode == "linear":
            return (linear_inverse_mm(pitch_rad, linear_fit(p), p, check=False),
                    linear_inverse_mm(roll_rad, linear_fit(r), r, check=False))
        if self.mode == "nominal":
            return inverse_mm(pitch_rad, p, check=False), inverse_mm(roll_rad, r, check=False)
        s4, s5 = compensated_inverse_mm(pitch_rad, roll_rad, self.delta_r4_mm, self.delta_r5_mm, L4, L5, p, r,
                                        check=False)
        if self.mode == "extended":
            s4, s5 = s4 + self.offset_stroke4_mm, s5 + self.offset_stroke5_mm
        return s4, s5

    def check_targets(self, targets_rad, plant: PlantParams, table: TableSpec = PAPER_TABLE) -> None:
        """Refuse (ValueError) any target beyond the table's working range or whose command on ``plant`` leaves
        the stroke range between the table's end stops (load_aware: at no load and at the rated payload)."""
        t = np.asarray(targets_rad, dtype=float).reshape(-1, 2)
        bad = np.abs(t) > table.angle_limit_rad + 1e-12
        if np.any(bad):
            i = int(np.flatnonzero(bad.any(axis=1))[0])
            raise ValueError(f"target {np.degrees(t[i]).round(4).tolist()} deg is beyond ±{table.angle_limit_deg:g} deg")
        payloads = (0.0, float(table.rated_payload_kg)) if self.mode == "load_aware" else (0.0,)
        for payload in payloads:
            self._check_commands(t, *self.commands_mm(t[:, 0], t[:, 1], plant, payload, table), table)

    def _check_commands(self, t, s4, s5, table: TableSpec = PAPER_TABLE) -> None:
        for s, layer in ((s4, "pitch"), (s5, "roll")):
            try:
                check_stroke_range(s, table.layers[layer], f"{self.mode} command")
            except ValueError as exc:
                g = table.layers[layer]
                s_arr = np.asarray(s, dtype=float)
                i = int(np.argmax(np.maximum(g.s_min_mm - s_arr, s_arr - g.s_max_mm)))
                raise ValueError(f"target {np.degrees(t[i]).round(4).tolist()} deg: {exc}") from None

    def fmu_parameters(self, plant: PlantParams) -> dict:
        """Compensator FMU parameters for driving ``plant``: the groove spacings are design dimensions, so the
        controller uses the ones the table is built with."""
        d = asdict(self)
        d["mode"] = CONTROLLERS[self.mode]
        d["L4_mm"], d["L5_mm"] = plant.L4_mm, plant.L5_mm
        return d
