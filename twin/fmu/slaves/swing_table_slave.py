"""SwingTable.fmu: the twin's plant (docs/model.md "Plant") as an FMI 2.0 co-simulation slave; a thin adapter over
``hltst_core.plant``. Inputs: the four actual cylinder lengths and the payload; outputs: true and measured
pose, the four cylinder loads."""
import struct
from math import isfinite

import numpy as np

from hltst_core import plant
from hltst_core.geometry import PlantParams
from hltst_fmu_base import INPUT, LOCAL, OUTPUT, PARAM, HltstSlave, add_geometry, check_finite, geometry_from
from pythonfmu.default_experiment import DefaultExperiment

_PLANT_DOC = {
    "delta_pitch_side1_mm": "contour error δ41 of the pitch groove, side 1",
    "delta_pitch_side2_mm": "contour error δ42 of the pitch groove, side 2",
    "delta_roll_side1_mm": "contour error δ51 of the roll groove, side 1",
    "delta_roll_side2_mm": "contour error δ52 of the roll groove, side 2",
    "L4_mm": "groove spacing of the pitch layer (coupling into roll)",
    "L5_mm": "groove spacing of the roll layer (coupling into pitch)",
    "contact_stiffness_N_per_mm": "radial stiffness k_c of one pulley support",
    "incl_bias_pitch_deg": "inclinometer bias, pitch axis",
    "incl_bias_roll_deg": "inclinometer bias, roll axis",
    "incl_noise_deg": "inclinometer white-noise standard deviation",
    "incl_quantum_deg": "inclinometer resolution",
}
_UNITS = {"N_per_mm": "N/mm", "mm": "mm", "deg": "deg"}   # the first suffix that matches: N_per_mm before mm
_NOISE_PAIRS = 256   # inclinometer noise samples drawn at a time (pairs: pitch, roll)
_BITS = struct.Struct("5d").pack   # the four lengths and the payload as bytes: bitwise comparison


class SwingTable(HltstSlave):
    description = "HLTST pitch/roll cradle plant: pose from cylinder lengths with contour errors, coupling, load"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=0.001)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        add_geometry(self)
        defaults = PlantParams()
        for name, doc in _PLANT_DOC.items():
            unit = next(u for suffix, u in _UNITS.items() if name.endswith(suffix))
            self.add(name, getattr(defaults, name), PARAM, unit, doc)
        self.add("pulleys_per_side", defaults.pulleys_per_side, PARAM, None, "pulleys sharing one side's load",
                 integer=True)
        self.add("seed", defaults.seed, PARAM, None, "seed of the inclinometer noise", integer=True)
        for layer, s_m in (("pitch", 180.0), ("roll", 155.0)):
            for side in (1, 2):
                self.add(f"len_{layer}_side{side}_mm", s_m, INPUT, "mm",
                         f"actual hinge-to-hinge length of the {layer} cylinder on side {side}")
        self.add("payload_kg", 0.0, INPUT, "kg", "payload mass at the table centre")
        self.add("pitch_rad", 0.0, OUTPUT, "rad", "true pitch angle of the table")
        self.add("roll_rad", 0.0, OUTPUT, "rad", "true roll angle of the table")
        self.add("pitch_measured_rad", 0.0, OUTPUT, "rad", "pitch reading of the inclinometer")
        self.add("roll_measured_rad", 0.0, OUTPUT, "rad", "roll reading of the inclinometer")
        for layer in ("pitch", "roll"):
            for side in (1, 2):
                self.add(f"force_{layer}_side{side}_N", 0.0, OUTPUT, "N",
                         f"load on the {layer} cylinder of side {side} (positive pushes the rod in)")
        self.add("contact_deflection_mm", 0.0, LOCAL, "mm", "radial deflection of one pulley support")
        self.add("fault_incl_mode", 0.0, INPUT, "1",
                 "fault injection: inclinometer 0 healthy, 1 stuck (readings freeze), 2 dropped out (readings NaN)")
        self.add_fault_port()
        self._rng = None
        self._noise, self._noise_used, self._noise_start = [], 0, None
        self._posed = None   # inputs (four lengths, payload) of the pose and forces now published

    def derive(self):
        self._geom = geometry_from(self)
        kw = {name: float(getattr(self, name)) for name in _PLANT_DOC}
        self._params = PlantParams(pulleys_per_side=int(self.pulleys_per_side), seed=int(self.seed), **kw)

    def setup(self):
        self.derive()
        self._rng = np.random.default_rng(int(self.seed))
        self._noise, self._noise_used, self._noise_start = [], 0, None
        self._posed = None
        self._update()

    def step(self, t, dt):
        self._update()

    def _update(self):
        lens = (self.len_pitch_side1_mm, self.len_pitch_side2_mm, self.len_roll_side1_mm, self.len_roll_side2_mm)
        if not isfinite(lens[0] + lens[1] + lens[2] + lens[3] + self.payload_kg):   # a finite sum: all finite
            check_finite(len_pitch_side1_mm=lens[0], len_pitch_side2_mm=lens[1], len_roll_side1_mm=lens[2],
                         len_roll_side2_mm=lens[3], payload_kg=self.payload_kg)
        if self.payload_kg < 0:
            raise ValueError(f"input payload_kg must be >= 0, got {self.payload_kg!r}")
        p = self._params
        payload = float(self.payload_kg)
        posed = (*lens, payload)
        last = self._posed
        # pose, forces and deflection depend on these inputs only (the parameters are fixed): the same inputs,
        # bit for bit (``==`` first; the bytes then tell 0.0 from −0.0), keep the outputs published
        if posed == last and _BITS(*posed) == _BITS(*last):
            pitch, roll = self.pitch_rad, self.roll_rad
        else:
            pitch_g, roll_g = self._geom
            (pitch, roll, self.force_pitch_side1_N, self.force_pitch_side2_N, self.force_roll_side1_N,
             self.force_roll_side2_N, self.contact_deflection_mm) = plant.table_outputs_scalar(*posed, p, pitch_g,
                                                                                               roll_g)
            self.pitch_rad, self.roll_rad = pitch, roll
            self._posed = posed
        n0, n1 = self._noise_pair()   # the noise sequence advances whatever the mode (a healed sensor continues it)
        mode = self.fault_incl_mode
        if mode < 0.5:
            self.pitch_measured_rad, self.roll_measured_rad = plant.inclinometer_pair_rad(pitch, roll, n0, n1, p)
        elif mode > 1.5:
            self.pitch_measured_rad = self.roll_measured_rad = float("nan")
        # stuck (1): the readings keep their last values

    def _noise_pair(self):
        """The next two standard normal samples of the inclinometer noise: the same sequence as drawing two per
        step, drawn ``_NOISE_PAIRS`` pairs at a time (a numpy call per step costs more than the model)."""
        i = self._noise_used
        if i >= len(self._noise):
            self._noise_start = self._rng.bit_generator.state
            self._noise = self._rng.standard_normal(2 * _NOISE_PAIRS).tolist()
            i = 0
        self._noise_used = i + 2
        return self._noise[i], self._noise[i + 1]

    def hidden_state(self):
        if self._rng is None:
            return {"rng": None}
        if self._noise_start is None:
            return {"rng": self._rng.bit_generator.state}
        return {"rng_block_start": self._noise_start, "noise_used": self._noise_used}

    def restore_hidden(self, state):
        self._posed = None   # the restored outputs are recomputed from the restored inputs at the next step
        if self._rng is None and (state.get("rng") is not None or state.get("rng_block_start") is not None):
            self._rng = np.random.default_rng(0)
        if state.get("rng_block_start") is not None:   # redraw the block, continue where the state was taken
            self._rng.bit_generator.state = state["rng_block_start"]
            self._noise_start = state["rng_block_start"]
            self._noise = self._rng.standard_normal(2 * _NOISE_PAIRS).tolist()
            self._noise_used = int(state["noise_used"])
        elif state.get("rng") is not None:
            self._rng.bit_generator.state = state["rng"]
            self._noise, self._noise_used, self._noise_start = [], 0, None
