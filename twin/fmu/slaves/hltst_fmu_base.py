"""Shared adapter layer of the hltst-twin FMUs (bundled into every FMU's resources).

What pythonfmu 0.7 does not do and this base adds:
- units and a UnitDefinitions block, and ModelStructure with Outputs (with dependencies) and InitialUnknowns,
  so that ``fmpy validate`` passes (override of ``to_xml``);
- FMU state that includes hidden (non-registered) dynamic state (``hidden_state``/``restore_hidden``);
- Python errors are logged through the FMI logger with fmi2Error and turned into an error status for the host
  instead of an exception escaping (``guarded``).

The module name is unique to this project (one interpreter serves all FMUs of a host process).
"""
import math
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Initial, Fmi2Status

PARAM = "parameter"
INPUT = "input"
OUTPUT = "output"
LOCAL = "local"

_CAUSALITY = {PARAM: Fmi2Causality.parameter, INPUT: Fmi2Causality.input,
              OUTPUT: Fmi2Causality.output, LOCAL: Fmi2Causality.local}


class HltstSlave(Fmi2Slave):
    """Base of the three slaves: declare variables with ``add``, implement ``setup`` and ``step``."""

    author = "hltst-twin"
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._units = {}
        self._failed = None
        self.fault_fail = 0.0   # a registered input once ``add_fault_port`` is called

    # -- declaration ------------------------------------------------------------------------------
    def add(self, name, start, kind, unit, description, integer=False):
        """Register a variable: ``kind`` is one of PARAM, INPUT, OUTPUT, LOCAL."""
        setattr(self, name, int(start) if integer else float(start))
        causality = _CAUSALITY[kind]
        extra = {}
        if kind == PARAM:
            extra = dict(variability=Fmi2Variability.fixed)
        elif kind == INPUT:
            extra = dict(variability=Fmi2Variability.discrete if integer else Fmi2Variability.continuous)
        elif kind in (OUTPUT, LOCAL):
            extra = dict(variability=Fmi2Variability.discrete if integer else Fmi2Variability.continuous)
            if kind == LOCAL:
                extra["initial"] = Fmi2Initial.calculated
        var_cls = Integer if integer else Real
        self.register_variable(var_cls(name, causality=causality, description=description, **extra))
        if unit and not integer:
            self._units[name] = unit

    # -- hooks for subclasses -----------------------------------------------------------------------
    def setup(self):
        """Check parameters and build the model state (called when initialisation ends)."""

    def step(self, t, dt):
        """Advance the model by dt [s] from time t."""
        raise NotImplementedError

    def hidden_state(self):
        """Dynamic state that is not a registered variable, as a JSON-able dict."""
        return {}

    def restore_hidden(self, state):
        """Inverse of ``hidden_state``."""

    # -- FMI ------------------------------------------------------------------------------------------
    def _real_names(self):
        names = getattr(self, "_real_by_vr", None)
        if names is None:
            names = self._real_by_vr = {vr: v.name for vr, v in self.vars.items() if isinstance(v, Real)}
        return names

    def get_real(self, vrs):
        """Faster than pythonfmu's (no per-variable lambdas): every Real is a plain float attribute."""
        names = self._real_names()
        d = self.__dict__
        try:
            return [d[names[vr]] for vr in vrs]
        except KeyError:
            return super().get_real(vrs)  # raises pythonfmu's TypeError for a non-Real reference

    def set_real(self, vrs, values):
        names = self._real_names()
        d = self.__dict__
        for vr, value in zip(vrs, values):
            name = names.get(vr)
            if name is None:
                super().set_real([vr], [value])
            else:
                d[name] = value

    def guarded(self, what, fn, *args):
        try:
            fn(*args)
            return True
        except Exception as exc:  # reported to the host through the FMI logger, never raised into it
            self._failed = f"{self.instance_name}: {what}: {type(exc).__name__}: {exc}"
            self.log(self._failed, Fmi2Status.error)
            return False

    def exit_initialization_mode(self):
        if not self.guarded("initialisation", self.setup):
            raise RuntimeError(self._failed)

    def add_fault_port(self):
        """The fault-injection input every slave has: > 0.5 makes the next doStep fail (fmi2Discard + message)."""
        self.add("fault_fail", 0.0, INPUT, "1", "fault injection: > 0.5 makes doStep fail (tests a host's error path)")

    def do_step(self, current_time, step_size):
        if self._failed is not None:
            self.log(f"{self.instance_name}: doStep after an error: {self._failed}", Fmi2Status.error)
            return False
        try:  # ``guarded`` inlined: the message is formatted only when the step fails
            if self.fault_fail > 0.5:
                raise RuntimeError("injected fault (input fault_fail)")
            self.step(current_time, step_size)
            return True
        except Exception as exc:  # reported to the host through the FMI logger, never raised into it
            self._failed = f"{self.instance_name}: doStep at t={current_time:.6f} s: {type(exc).__name__}: {exc}"
            self.log(self._failed, Fmi2Status.error)
            return False

    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        state["__hidden__"] = self.hidden_state()
        return state

    def _set_fmu_state(self, state):
        state = dict(state)
        hidden = state.pop("__hidden__", {})
        super()._set_fmu_state(state)
        self.restore_hidden(hidden)

    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        variables = root.find("ModelVariables")
        # units on Real variables
        for sv in variables.findall("ScalarVariable"):
            unit = self._units.get(sv.get("name"))
            real = sv.find("Real")
            if unit and real is not None:
                real.set("unit", unit)
        units = sorted(set(self._units.values()))
        if units:
            ud = Element("UnitDefinitions")
            for u in units:
                SubElement(ud, "Unit", {"name": u})
            children = list(root)
            pos = children.index(root.find("CoSimulation")) + 1
            root.insert(pos, ud)
        # ModelStructure: outputs depend on the inputs (their values at the start of the step)
        old = root.find("ModelStructure")
        root.remove(old)
        ms = SubElement(root, "ModelStructure")
        idx = {v.name: i + 1 for i, v in enumerate(self.vars.values())}
        inputs = [str(idx[v.name]) for v in self.vars.values() if v.causality == Fmi2Causality.input]
        outs = [v for v in self.vars.values() if v.causality == Fmi2Causality.output]
        if outs:
            o = SubElement(ms, "Outputs")
            for v in outs:
                SubElement(o, "Unknown", {"index": str(idx[v.name]), "dependencies": " ".join(inputs)})
            iu = SubElement(ms, "InitialUnknowns")
            for v in outs:
                SubElement(iu, "Unknown", {"index": str(idx[v.name])})
        return root


def check_finite(**values):
    for k, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"input {k} must be finite, got {v!r}")


GEOMETRY_KEYS = (("r_mm", "groove radius r"), ("m_mm", "hinge radius m"), ("s_m_mm", "stroke at 0 rad s_m"),
                 ("s_max_mm", "maximum stroke"), ("s_min_mm", "minimum stroke"),
                 ("l_mm", "centre radius l (table centre to groove centre)"))


END_STOP_KEYS = (("end_stop_min_mm", "cylinder length at the retracted end stop"),
                 ("end_stop_max_mm", "cylinder length at the extended end stop"))


def add_geometry(slave, end_stops: bool = False):
    """Register the Table 1 geometry of both layers as parameters pitch_r_mm … roll_l_mm (and, with
    ``end_stops``, the cylinders' end stops pitch_end_stop_min_mm … roll_end_stop_max_mm)."""
    from hltst_core.geometry import LAYERS

    for layer, geom in LAYERS.items():
        for key, text in GEOMETRY_KEYS + (END_STOP_KEYS if end_stops else ()):
            slave.add(f"{layer}_{key}", getattr(geom, key), PARAM, "mm", f"{layer} layer: {text} (Table 1)")


def geometry_from(slave):
    """(pitch, roll) LayerGeometry from the registered parameters (validated by LayerGeometry)."""
    from hltst_core.geometry import LAYERS, LayerGeometry

    out = []
    for layer, geom in LAYERS.items():
        kw = {key: float(getattr(slave, f"{layer}_{key}")) for key, _ in GEOMETRY_KEYS + END_STOP_KEYS
              if hasattr(slave, f"{layer}_{key}")}
        L = float(getattr(slave, "L4_mm" if layer == "pitch" else "L5_mm"))
        out.append(LayerGeometry(layer, L_mm=L, **kw))
    return tuple(out)
