"""Table 1 geometry and the twin's plant defaults: the one source of these numbers.

Every length is in millimetres, every angle in radians unless the name says otherwise.
The numbers are the paper's Table 1 and the plant defaults (docs/model.md "The mechanism" and "Plant").
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .hydraulics import CylinderParams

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
    """Geometry of one circular-groove pulley layer (paper Table 1; docs/model.md "The mechanism").

    r_mm: groove radius r; m_mm: hinge radius m; s_m_mm: stroke at 0 rad; s_min_mm/s_max_mm: stroke
    limits; l_mm: centre radius (table centre to groove centre O); L_mm: groove spacing between the two
    sides (not in the paper; inferred from its Eq. 29/30); end_stop_min_mm/end_stop_max_mm: the cylinder
    lengths at the retracted/extended end stops (default s_min − END_STOP_MARGIN_MM / s_max +
    END_STOP_MARGIN_MM). [s_min, s_max] is the working range (the stroke of ±angle_limit); a command is
    executable as long as it stays between the end stops.
    """

    name: str
    r_mm: float
    m_mm: float
    s_m_mm: float
    s_max_mm: float
    s_min_mm: float
    l_mm: float
    L_mm: float
    end_stop_min_mm: float | None = None
    end_stop_max_mm: float | None = None

    def __post_init__(self) -> None:
        given = self.end_stop_min_mm is not None or self.end_stop_max_mm is not None
        if self.end_stop_min_mm is None:
            object.__setattr__(self, "end_stop_min_mm", self.s_min_mm - END_STOP_MARGIN_MM)
        if self.end_stop_max_mm is None:
            object.__setattr__(self, "end_stop_max_mm", self.s_max_mm + END_STOP_MARGIN_MM)
        for key in ("r_mm", "m_mm", "s_m_mm", "s_max_mm", "s_min_mm", "l_mm", "L_mm", "end_stop_min_mm",
                    "end_stop_max_mm"):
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
        if not self.end_stop_min_mm <= self.s_min_mm:
            raise ValueError(f"{self.name}: end_stop_min_mm {self.end_stop_min_mm} is inside the working range "
                             f"(above s_min_mm {self.s_min_mm})")
        if not self.end_stop_max_mm >= self.s_max_mm:
            raise ValueError(f"{self.name}: end_stop_max_mm {self.end_stop_max_mm} is inside the working range "
                             f"(below s_max_mm {self.s_max_mm})")
        if given and not self.end_stops_reachable():
            raise ValueError(f"{self.name}: the end stops [{self.end_stop_min_mm}, {self.end_stop_max_mm}] mm are "
                             f"not reachable by a triangle with sides r, m (|r − m| < length < r + m)")


    def end_stops_reachable(self) -> bool:
        """True when a triangle with sides r, m closes at both end stops (|r − m| < length < r + m)."""
        return abs(self.r_mm - self.m_mm) < self.end_stop_min_mm and self.end_stop_max_mm < self.r_mm + self.m_mm


PITCH = LayerGeometry("pitch", r_mm=280.0, m_mm=320.0, s_m_mm=180.0, s_max_mm=204.3, s_min_mm=155.6,
                      l_mm=210.0, L_mm=132.4)
ROLL = LayerGeometry("roll", r_mm=280.0, m_mm=330.0, s_m_mm=155.0, s_max_mm=179.4, s_min_mm=130.8,
                     l_mm=220.0, L_mm=250.9)
LAYERS = {"pitch": PITCH, "roll": ROLL}

#: Rated payload of the table [kg].
RATED_LOAD_KG = 2500.0


@dataclass(frozen=True)
class PlantParams:
    """The twin's truth (docs/model.md "Plant"): contour errors per side, load compliance and sensors.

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
    # The design suggested 1.5e5 N/mm; at that value the load changes the pose by < 0.001 deg, far below the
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


#: The cylinder parameters a table describes (all of ``CylinderParams`` but the lengths, which follow the
#: layer's end stops and s_m).
CYLINDER_KEYS = tuple(f.name for f in fields(CylinderParams)
                      if f.name not in ("length_min_mm", "length_max_mm", "length_start_mm"))
#: What a table says about its pulleys and inclinometer: the PlantParams fields that belong to the machine.
MACHINE_PLANT_KEYS = ("contact_stiffness_N_per_mm", "pulleys_per_side", "incl_noise_deg", "incl_quantum_deg")


@dataclass(frozen=True)
class TableSpec:
    """One swing table of this family: its name, rated payload, working range, both layers' geometry and the
    machine's parts (cylinders' hydraulics and masses, pulleys, inclinometer).

    name: the table's name (logs and identification.json carry it); rated_payload_kg: rated payload [kg];
    angle_limit_rad: the working range of both angles is ±angle_limit_rad; pitch/roll: the layers;
    cylinder: one cylinder's parameters (its lengths are replaced per layer: end stops and s_m);
    contact_stiffness_N_per_mm, pulleys_per_side: the pulley supports; incl_noise_deg, incl_quantum_deg: the
    inclinometer. The defaults of PlantParams' machine fields come from here (``plant_params``).
    """

    name: str
    rated_payload_kg: float
    angle_limit_rad: float
    pitch: LayerGeometry
    roll: LayerGeometry
    cylinder: CylinderParams = field(default_factory=CylinderParams)
    contact_stiffness_N_per_mm: float = 1.0e4
    pulleys_per_side: int = 2
    incl_noise_deg: float = 0.005
    incl_quantum_deg: float = 0.001

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rated_payload_kg) and self.rated_payload_kg > 0):
            raise ValueError(f"rated_payload_kg must be a positive finite mass, got {self.rated_payload_kg!r}")
        if not (math.isfinite(self.angle_limit_rad) and 0 < self.angle_limit_rad < math.pi / 4):
            raise ValueError(f"angle_limit must be within (0, 45) deg, got {math.degrees(self.angle_limit_rad)!r}")
        if self.pitch.name != "pitch" or self.roll.name != "roll":
            raise ValueError("the layers must be named pitch and roll")

    @property
    def layers(self) -> dict:
        """{"pitch": LayerGeometry, "roll": LayerGeometry}."""
        return {"pitch": self.pitch, "roll": self.roll}

    @property
    def angle_limit_deg(self) -> float:
        return math.degrees(self.angle_limit_rad)

    def plant_params(self, **values) -> PlantParams:
        """PlantParams of this table: groove spacings, pulleys and inclinometer from the table, the rest default,
        then ``values`` (an experiment's plant: contour errors, biases, seed, overrides)."""
        base = {"L4_mm": self.pitch.L_mm, "L5_mm": self.roll.L_mm,
                **{k: getattr(self, k) for k in MACHINE_PLANT_KEYS}}
        return PlantParams(**{**base, **values})

    def plant_defaults(self) -> dict:
        """The PlantParams fields as a dict, with this table's values where it has them."""
        return asdict(self.plant_params())

    def cylinder_params(self, layer: str) -> CylinderParams:
        """One cylinder of ``layer``: the table's hydraulics with the layer's end stops and s_m."""
        g = self.layers[layer]
        return replace(self.cylinder, length_min_mm=g.end_stop_min_mm, length_max_mm=g.end_stop_max_mm,
                       length_start_mm=g.s_m_mm)

    def as_dict(self) -> dict:
        """JSON-ready description (the keys of a table file; angle in degrees); ``from_dict`` reads it back."""
        def layer(g):
            return {k: getattr(g, k) for k in LAYER_KEYS}

        return {"name": self.name, "rated_payload_kg": self.rated_payload_kg, "angle_limit_deg": self.angle_limit_deg,
                "pitch": layer(self.pitch), "roll": layer(self.roll),
                "cylinders": {k: getattr(self.cylinder, k) for k in CYLINDER_KEYS},
                "pulleys": {"per_side": self.pulleys_per_side,
                            "contact_stiffness_N_per_mm": self.contact_stiffness_N_per_mm},
                "inclinometer": {"noise_deg": self.incl_noise_deg, "quantum_deg": self.incl_quantum_deg}}

    @classmethod
    def from_dict(cls, d: dict) -> "TableSpec":
        """The inverse of ``as_dict`` (ValueError on a missing or bad value)."""
        try:
            cyl = d.get("cylinders", {})
            pul, inc = d.get("pulleys", {}), d.get("inclinometer", {})
            return cls(str(d["name"]), float(d["rated_payload_kg"]), math.radians(float(d["angle_limit_deg"])),
                       LayerGeometry("pitch", **{k: float(v) for k, v in d["pitch"].items()}),
                       LayerGeometry("roll", **{k: float(v) for k, v in d["roll"].items()}),
                       replace(CylinderParams(), **{k: float(v) for k, v in cyl.items()}),
                       float(pul.get("contact_stiffness_N_per_mm", 1.0e4)), int(pul.get("per_side", 2)),
                       float(inc.get("noise_deg", 0.005)), float(inc.get("quantum_deg", 0.001)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a table description: {exc!r}") from None


#: The keys of one layer in a table file and in ``TableSpec.as_dict``.
LAYER_KEYS = ("r_mm", "m_mm", "s_m_mm", "s_min_mm", "s_max_mm", "l_mm", "L_mm", "end_stop_min_mm", "end_stop_max_mm")

#: The paper's table (Table 1, 2.5 t rated, ±5°) with the twin's default machine parts: ``twin/tables/paper.toml``
#: says the same, and every command uses it unless given another table.
PAPER_TABLE = TableSpec("paper", RATED_LOAD_KG, ANGLE_LIMIT_RAD, PITCH, ROLL)


__all__ = [
    "ANGLE_LIMIT_RAD", "END_STOP_MARGIN_MM", "G_M_PER_S2", "LayerGeometry", "PITCH", "ROLL", "LAYERS",
    "RATED_LOAD_KG", "PlantParams", "plant_param_names", "TableSpec", "PAPER_TABLE", "LAYER_KEYS", "CYLINDER_KEYS",
    "MACHINE_PLANT_KEYS",
]
