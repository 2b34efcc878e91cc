"""HydraulicCylinder.fmu: one valve-controlled differential cylinder with its P position loop (docs/model.md "Cylinder");
a thin adapter over ``hltst_core.hydraulics``. Four instances drive the table."""
import struct
from dataclasses import fields

from hltst_core import hydraulics as hy
from hltst_fmu_base import INPUT, LOCAL, OUTPUT, PARAM, HltstSlave, check_finite
from pythonfmu.default_experiment import DefaultExperiment

_DOC = {
    "length_min_mm": ("mm", "hinge-to-hinge length at the retracted end stop"),
    "length_max_mm": ("mm", "hinge-to-hinge length at the extended end stop"),
    "length_start_mm": ("mm", "initial length"),
    "bore_mm": ("mm", "piston diameter"),
    "rod_mm": ("mm", "rod diameter"),
    "supply_pressure_Pa": ("Pa", "supply pressure p_s"),
    "tank_pressure_Pa": ("Pa", "tank (return) pressure p_t"),
    "valve_rated_flow_L_min": ("L/min", "servo valve rated flow per land at valve_rated_dp_Pa"),
    "valve_rated_dp_Pa": ("Pa", "pressure drop per land at rated flow"),
    "spool_time_constant_s": ("s", "first-order spool time constant"),
    "bulk_modulus_Pa": ("Pa", "effective bulk modulus of the oil (hoses included)"),
    "dead_volume_L": ("L", "dead volume per chamber (hoses included)"),
    "moving_mass_kg": ("kg", "moving mass: rod, pulley carriage and a share of the table's inertia"),
    "viscous_friction_N_s_per_m": ("N.s/m", "viscous friction coefficient"),
    "coulomb_friction_N": ("N", "Coulomb friction force"),
    "coulomb_velocity_mm_s": ("mm/s", "velocity of the tanh regularisation of Coulomb friction"),
    "error_saturation_mm": ("mm", "position error at which the P controller saturates the valve"),
    "deadband_mm": ("mm", "in-position window: no valve command while |position error| < deadband"),
    "leakage_m3_per_s_Pa": ("m3/(s.Pa)", "internal leakage coefficient across the piston"),
    "sensor_quantum_mm": ("mm", "displacement sensor resolution"),
    "max_substep_s": ("s", "largest internal integration sub-step"),
}
assert set(_DOC) == {f.name for f in fields(hy.CylinderParams)}
_BITS = struct.Struct("5d").pack   # a step's inputs or the state, as bytes: bitwise comparison (0.0 vs −0.0)


class HydraulicCylinder(HltstSlave):
    description = "Valve-controlled differential hydraulic cylinder with a proportional position loop"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=0.001)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        defaults = hy.CylinderParams()
        for name, (unit, doc) in _DOC.items():
            self.add(name, getattr(defaults, name), PARAM, unit, doc)
        self.add("length_cmd_mm", defaults.length_start_mm, INPUT, "mm", "length command of the position loop")
        self.add("load_N", 0.0, INPUT, "N", "external load on the rod (positive pushes the rod in)")
        self.add("length_mm", defaults.length_start_mm, OUTPUT, "mm", "actual hinge-to-hinge length")
        self.add("extension_measured_mm", 0.0, OUTPUT, "mm", "displacement sensor reading (extension)")
        self.add("velocity_mm_s", 0.0, OUTPUT, "mm/s", "rod velocity")
        self.add("p_a_Pa", 0.0, OUTPUT, "Pa", "cap-side chamber pressure")
        self.add("p_b_Pa", 0.0, OUTPUT, "Pa", "rod-side chamber pressure")
        self.add("force_N", 0.0, OUTPUT, "N", "hydraulic force p_a A_a − p_b A_b")
        self.add("spool_position", 0.0, LOCAL, "1", "normalised spool position (−1..1)")
        self.add("position_error_mm", 0.0, LOCAL, "mm", "length command − measured length")
        self.add("fault_supply_scale", 1.0, INPUT, "1", "fault injection: fraction of the supply pressure available")
        self.add("fault_leakage_m3_per_s_Pa", 0.0, INPUT, "m3/(s.Pa)", "fault injection: extra internal leakage")
        self.add("fault_sensor_drift_mm_s", 0.0, INPUT, "mm/s", "fault injection: displacement-sensor drift rate")
        self.add("fault_cmd_offset_mm", 0.0, INPUT, "mm", "fault injection: offset added to the length command")
        self.add("sensor_offset_mm", 0.0, LOCAL, "mm", "accumulated displacement-sensor drift")
        self.add_fault_port()
        self._state = None
        self._rest = None   # (params, input bytes) of which the state is a fixed point, else None

    def derive(self):
        self._params = hy.CylinderParams(**{name: float(getattr(self, name)) for name in _DOC})
        self._leaky_params = None

    def setup(self):
        self._rest = None
        self.derive()
        check_finite(load_N=self.load_N, length_cmd_mm=self.length_cmd_mm)
        self._state = hy.initial_state(self._params, self.load_N).as_tuple()   # (x, v, p_a, p_b, spool)
        self._publish(self._state, self.length_cmd_mm + self.fault_cmd_offset_mm, self.sensor_offset_mm)

    def step(self, t, dt):
        p = self._params
        if self.fault_leakage_m3_per_s_Pa != 0.0:
            p = self._leaky(self.fault_leakage_m3_per_s_Pa)
        drift = self.fault_sensor_drift_mm_s
        if drift != 0.0:   # (offset + 0.0 is the offset: skipping it changes no bit)
            self.sensor_offset_mm += drift * dt
        cmd = self.length_cmd_mm + self.fault_cmd_offset_mm
        load, scale, offset = self.load_N, self.fault_supply_scale, self.sensor_offset_mm
        rest = self._rest
        if rest is not None:
            if rest[0] is p and rest[1] == _BITS(cmd, load, dt, scale, offset):
                return   # advancing a fixed point with the same inputs returns it again: state and outputs stay
            self._rest = None
        old = self._state
        self._state = new = hy.advance_values(p, old, cmd, load, dt, scale, offset)
        # a table holding its pose reaches a bitwise fixed point (quantised sensor, deadband): remember it
        # (``==`` first, which fails at once while the cylinder moves; the bytes then tell 0.0 from −0.0)
        if new == old and _BITS(*new) == _BITS(*old):
            self._rest = (p, _BITS(cmd, load, dt, scale, offset))
        self._publish(new, cmd, offset)

    def _leaky(self, extra):
        cached = getattr(self, "_leaky_params", None)
        if cached is None or cached[0] != extra:
            from dataclasses import replace

            cached = self._leaky_params = (extra, replace(self._params,
                                                          leakage_m3_per_s_Pa=self._params.leakage_m3_per_s_Pa + extra))
        return cached[1]

    def _publish(self, state, cmd, offset):
        """The outputs of ``state`` for the length command ``cmd`` (fault offset included) and the sensor offset
        ``offset`` [mm]: ``hy.length_mm`` and ``hy.hydraulic_force_N`` inlined, the reading by ``hy.quantised``
        as in ``hy.measured_extension_mm`` (the same results bit for bit; the calls cost ~0.3 µs a step)."""
        p = self._params
        x, v, pa, pb, spool = state
        x_mm = x * 1e3
        lmin = p.length_min_mm
        self.length_mm = lmin + x_mm
        measured = self.extension_measured_mm = hy.quantised(x_mm + offset, p.sensor_quantum_mm)
        self.velocity_mm_s = v * 1e3
        self.p_a_Pa = pa
        self.p_b_Pa = pb
        self.force_N = pa * p.area_a_m2 - pb * p.area_b_m2
        self.spool_position = spool
        self.position_error_mm = cmd - (lmin + measured)

    def hidden_state(self):
        return {"cyl": list(self._state) if self._state is not None else None}

    def restore_hidden(self, state):
        self._rest = None
        if state.get("cyl") is not None:
            self._state = tuple(float(v) for v in state["cyl"])
