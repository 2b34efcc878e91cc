"""Table 1 geometry and the twin's plant defaults: the one source of these numbers.

Every length is in millimetres, every angle in radians unless the name says otherwise.
The numbers come from SPEC §2 (paper Table 1) and SPEC §6 (plant defaults).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Working range of both table angles: +-5 deg (the paper's +-0.0278*pi rad).
ANGLE_LIMIT_RAD = float(np.deg2rad(5.0))

#: Table 1's s_min/s_max bound the working range (±5°); the cylinders' end stops sit this far beyond them,
#: and a command is executable (not refused) as long as it stays between the end stops. The margin covers
#: the 0.1 mm print resolution of Table 1 (the nominal roll inverse at −5° is 130.776 mm against 130.8 mm)
#: and the linear baseline model's residual (up to 0.017°, i.e. ~0.1 mm, at the range ends).
END_STOP_MARGIN_MM = 0.5

#: Standard gravity [m/s^2].
G_M_PER_S2 = 9.80665


@dataclass(frozen=True)
class LayerGeometry:
    """Geometry of one circular-groove pulley layer (paper Table 1, SPEC §2).

    r_mm: groove radius r; m_mm: hinge radius m; s_m_mm: stroke at 0 rad; s_min_mm/s_max_mm: stroke
    limits; l_mm: centre radius (table centre to groove centre O); L_mm: groove spacing between the two
    sides (not in the paper; inferred from its Eq. 29/30).
    """

    name: str
    r_mm: float
    m_mm: float
    s_m_mm: float
    s_max_mm: float
    s_min_mm: float
    l_mm: float
    L_mm: float

    def __post_init__(self) -> None:
        for key in ("r_mm", "m_mm", "s_m_mm", "s_max_mm", "s_min_mm", "l_mm", "L_mm"):
            value = getattr(self, key)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{self.name}.{key} must be a positive finite length, got {value!r}")
        if not self.s_min_mm < self.s_m_mm < self.s_max_mm:
            raise ValueError(
                f"{self.name}: need s_min_mm < s_m_mm < s_max_mm, got "
                f"{self.s_min_mm} / {self.s_m_mm} / {self.s_max_mm}"
            )
        if not (abs(self.r_mm - self.m_mm) < self.s_min_mm and self.s_max_mm < self.r_mm + self.m_mm):
            raise ValueError(f"{self.name}: the stroke range is not reachable by a triangle with sides r, m")


PITCH = LayerGeometry("pitch", r_mm=280.0, m_mm=320.0, s_m_mm=180.0, s_max_mm=204.3, s_min_mm=155.6,
                      l_mm=210.0, L_mm=132.4)
ROLL = LayerGeometry("roll", r_mm=280.0, m_mm=330.0, s_m_mm=155.0, s_max_mm=179.4, s_min_mm=130.8,
                     l_mm=220.0, L_mm=250.9)
LAYERS = {"pitch": PITCH, "roll": ROLL}

#: Rated payload of the table [kg].
RATED_LOAD_KG = 2500.0


@dataclass(frozen=True)
class PlantParams:
    """The twin's truth (SPEC §6): contour errors per side, load compliance and sensors.

    delta_*_mm: radial contour error of side 1/2 of a layer's groove; L4_mm/L5_mm: groove spacing used by
    the coupling; contact_stiffness_N_per_mm: radial stiffness k_c of one pulley support;
    pulleys_per_side: how many pulleys share one side's load; incl_*: inclinometer bias, white-noise
    standard deviation and quantum [deg]; seed: noise seed. (The displacement sensor is part of the cylinder.)
    """

    delta_pitch_side1_mm: float = 0.0
    delta_pitch_side2_mm: float = -0.25
    delta_roll_side1_mm: float = 0.0
    delta_roll_side2_mm: float = -0.65
    L4_mm: float = PITCH.L_mm
    L5_mm: float = ROLL.L_mm
    # Effective radial stiffness of one pulley support (contact, axle and groove flange in series).
    # SPEC §6 suggests 1.5e5 N/mm; at that value the load changes the pose by < 0.001 deg, far below the
    # inclinometer noise, so the default is chosen so that a 2.5 t payload visibly degrades the
    # compensation identified at no load (README "Plant"); set 1.5e5 to get the stiff table.
    contact_stiffness_N_per_mm: float = 1.0e4
    pulleys_per_side: int = 2
    incl_bias_pitch_deg: float = 0.0
    incl_bias_roll_deg: float = 0.0
    incl_noise_deg: float = 0.005
    incl_quantum_deg: float = 0.001
    seed: int = 0

    def __post_init__(self) -> None:
        for key, value in self.__dict__.items():
            if not np.isfinite(value):
                raise ValueError(f"plant.{key} must be finite, got {value!r}")
        for key in ("L4_mm", "L5_mm", "contact_stiffness_N_per_mm", "pulleys_per_side"):
            if getattr(self, key) <= 0:
                raise ValueError(f"plant.{key} must be positive, got {getattr(self, key)!r}")
        for key in ("incl_noise_deg", "incl_quantum_deg"):
            if getattr(self, key) < 0:
                raise ValueError(f"plant.{key} must be >= 0, got {getattr(self, key)!r}")

    @property
    def delta_r4_mm(self) -> float:
        """Side difference of the pitch layer, Δr4 = δ42 − δ41 [mm]."""
        return self.delta_pitch_side2_mm - self.delta_pitch_side1_mm

    @property
    def delta_r5_mm(self) -> float:
        """Side difference of the roll layer, Δr5 = δ52 − δ51 [mm]."""
        return self.delta_roll_side2_mm - self.delta_roll_side1_mm


def plant_param_names() -> list[str]:
    """Names of the plant parameters (the SwingTable FMU parameter names)."""
    return [f for f in PlantParams.__dataclass_fields__]


__all__ = [
    "ANGLE_LIMIT_RAD", "END_STOP_MARGIN_MM", "G_M_PER_S2", "LayerGeometry", "PITCH", "ROLL", "LAYERS",
    "RATED_LOAD_KG", "PlantParams", "plant_param_names",
]
