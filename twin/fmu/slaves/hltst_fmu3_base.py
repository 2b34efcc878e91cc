"""FMI 3.0 adapter of the hltst-twin FMUs (bundled into every FMI 3.0 FMU's resources).

The models are defined once, in the slave modules, on ``HltstSlave`` of ``hltst_fmu_base`` (the FMI 2.0 adapter
on pythonfmu). An FMI 3.0 FMU is built from the same slave module: ``twin.fmu.fmi3`` stages it with its
``hltst_fmu_base`` import pointed at this module, whose ``HltstSlave`` has the same interface on pythonfmu3's
``Fmi3Slave``. What differs per FMI version lives here, and only that:

- ``add`` registers Float64/Int32 variables (FMI 2.0: Real/Integer) with their units;
- ``to_xml`` adds the UnitDefinitions block and the outputs' dependencies on the inputs (``fmpy validate``);
- the fast ``get_float64``/``set_float64`` (every Float64 is a plain float attribute);
- FMU state get/set/serialise (``_get_fmu_state``/``_set_fmu_state``, ``_fmu_state_to_bytes``/
  ``_fmu_state_from_bytes``) through ``state_of``/``restore_state``: the base's version-neutral portable state
  (``state_dict``/``apply_state``, ``encode_state``/``decode_state``: every variable, whether initialisation ran,
  the hidden state, under a header naming the instantiation token), so a fresh instance, in this process or another,
  continues bit for bit. pythonfmu3 0.3.4 treats a Python exception in any of these as fatal (it frees the instance
  and returns fmi3Fatal), so none raises: the native loader (fmu_loader3.c) refuses foreign or damaged states with
  fmi3Error before Python sees them; a well-formed state that Python refuses is logged with fmi3Error and fails
  the next doStep.

The version-neutral behaviour (error guarding, the fault port, ``do_step``, the geometry parameters, input
checks) is the FMI 2.0 adapter's own code, used as is. FMI 3.0 adds the independent variable ``time``.
"""
from xml.etree.ElementTree import Element, SubElement

import hltst_fmu_base as _v2
from hltst_fmu_base import (GEOMETRY_KEYS, INPUT, LOCAL, OUTPUT, PARAM, add_geometry,  # noqa: F401 (re-exported)
                            check_finite, geometry_from)
from pythonfmu3 import Fmi3Causality, Fmi3Slave, Fmi3Status, Fmi3StepResult, Fmi3Variability, Float64, Int32
from pythonfmu3.enums import Fmi3Initial

#: what do_step returns: pythonfmu3 reads ``status`` (and ``terminateSimulation``) off the result; a result that
#: has them spares it two failed attribute look-ups (two exceptions) per step, which a bool would cost
_STEP_OK = Fmi3StepResult(status=Fmi3Status.ok)
_STEP_DISCARD = Fmi3StepResult(status=Fmi3Status.discard)

_CAUSALITY = {PARAM: Fmi3Causality.parameter, INPUT: Fmi3Causality.input,
              OUTPUT: Fmi3Causality.output, LOCAL: Fmi3Causality.local}


def state_of(slave) -> dict:
    """The FMU state: the base's version-neutral ``state_dict`` (JSON-able; ``encode_state`` serialises it)."""
    return slave.state_dict()


def restore_state(slave, state) -> None:
    """Inverse of ``state_of``; never raises (pythonfmu3 would free the instance): a state the base refuses
    (``StateError``) or that fails to apply is logged with fmi3Error and fails the next doStep (``refuse_state``)."""
    try:
        slave.apply_state(state)
    except Exception as exc:
        slave.refuse_state(exc)


class HltstSlave(Fmi3Slave):
    """The FMI 3.0 twin of ``hltst_fmu_base.HltstSlave``: declare variables with ``add``, implement ``setup`` and
    ``step``."""

    author = "hltst-twin"
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        # Fmi3SlaveBase sets these on the instance (None): the class attributes above are the FMU's
        self.author, self.license, self.version = type(self).author, type(self).license, type(self).version
        self.description = getattr(type(self), "description", None)
        self.default_experiment = getattr(type(self), "default_experiment", None)
        self._units = {}
        self._failed = None
        self._initialised = False   # as in the FMI 2.0 adapter: True once setup ran or an initialised state came
        self.fault_fail = 0.0
        # FMI 3.0 wants exactly one independent variable: the simulation time (value reference 0)
        self.time = 0.0
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous, description="simulation time",
                                       unit="s"))
        self._units["time"] = "s"

    # the FMI 2.0 adapter's version-neutral methods, the same functions
    setup = _v2.HltstSlave.setup
    step = _v2.HltstSlave.step
    hidden_state = _v2.HltstSlave.hidden_state
    restore_hidden = _v2.HltstSlave.restore_hidden
    guarded = _v2.HltstSlave.guarded
    exit_initialization_mode = _v2.HltstSlave.exit_initialization_mode
    derive = _v2.HltstSlave.derive
    _parameter_key = _v2.HltstSlave._parameter_key   # exit_initialization_mode records it
    # the portable state, version-neutral in the FMI 2.0 adapter (the instantiation token read as the GUID is)
    build_id = _v2.HltstSlave.build_id
    state_dict = _v2.HltstSlave.state_dict
    state_bytes = _v2.HltstSlave.state_bytes
    check_state = _v2.HltstSlave.check_state
    apply_state = _v2.HltstSlave.apply_state
    restore_state = _v2.HltstSlave.restore_state
    refuse_state = _v2.HltstSlave.refuse_state
    _integer_flags = _v2.HltstSlave._integer_flags
    _fmu_state_to_bytes = _v2.HltstSlave.__dict__["_fmu_state_to_bytes"]       # staticmethods, never raising
    _fmu_state_from_bytes = _v2.HltstSlave.__dict__["_fmu_state_from_bytes"]
    add_fault_port = _v2.HltstSlave.add_fault_port

    def add(self, name, start, kind, unit, description, integer=False):
        """Register a variable: ``kind`` is one of PARAM, INPUT, OUTPUT, LOCAL (as in the FMI 2.0 adapter)."""
        setattr(self, name, int(start) if integer else float(start))
        causality = _CAUSALITY[kind]
        if kind == PARAM:
            extra = dict(variability=Fmi3Variability.fixed)
        else:
            extra = dict(variability=Fmi3Variability.discrete if integer else Fmi3Variability.continuous)
            if kind == LOCAL:
                extra["initial"] = Fmi3Initial.calculated
        if integer:
            var = Int32(name, causality=causality, description=description, **extra)
        else:
            var = Float64(name, causality=causality, description=description, unit=unit or None, **extra)
            if unit:
                self._units[name] = unit
        self.register_variable(var)

    # -- FMI ------------------------------------------------------------------------------------------
    def setup_experiment(self, start_time):
        self.time = float(start_time)

    def do_step(self, current_time, step_size):
        if _v2.HltstSlave.do_step(self, current_time, step_size):
            self.time = current_time + step_size
            return _STEP_OK
        return _STEP_DISCARD

    def _float_names(self):
        names = getattr(self, "_float_by_vr", None)
        if names is None:
            names = self._float_by_vr = {vr: v.name for vr, v in self.vars.items() if isinstance(v, Float64)}
        return names

    def get_float64(self, vrs):
        names = self._float_names()
        d = self.__dict__
        try:
            return [d[names[vr]] for vr in vrs]
        except KeyError:
            return super().get_float64(vrs)   # pythonfmu3's TypeError for a non-Float64 reference

    def set_float64(self, vrs, values):
        """As the FMI 2.0 base's set_real: any double into a Float64 variable, in any mode (the loader relies on
        it)."""
        names = self._float_names()
        d = self.__dict__
        for vr, value in zip(vrs, values):
            name = names.get(vr)
            if name is None:
                super().set_float64([vr], [value])
            else:
                d[name] = value

    def _get_fmu_state(self):
        return state_of(self)

    def _set_fmu_state(self, state):
        restore_state(self, state)

    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        units = sorted(set(self._units.values()))
        if units:
            ud = Element("UnitDefinitions")
            for u in units:
                SubElement(ud, "Unit", {"name": u})
            old = root.find("UnitDefinitions")
            if old is not None:
                root.remove(old)
            root.insert(list(root).index(root.find("CoSimulation")) + 1, ud)
        # ModelStructure: outputs depend on the inputs (their values at the start of the step)
        inputs = " ".join(str(v.value_reference) for v in self.vars.values() if v.causality == Fmi3Causality.input)
        for out in root.find("ModelStructure").findall("Output"):
            out.set("dependencies", inputs)
        return root
