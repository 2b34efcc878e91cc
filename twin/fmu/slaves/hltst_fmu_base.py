"""Shared adapter layer of the hltst-twin FMUs (bundled into every FMU's resources).

What pythonfmu 0.7 does not do and this base adds:
- units and a UnitDefinitions block, and ModelStructure with Outputs (with dependencies) and InitialUnknowns,
  so that ``fmpy validate`` passes (override of ``to_xml``);
- a portable FMU state (``state_bytes``/``restore_state``, version-neutral; the FMI 2.0 glue below): every
  registered variable (parameters included), whether initialisation ran, the hidden dynamic state
  (``hidden_state``/``restore_hidden``: integrator, noise generator), and a header that names the FMU's build
  (GUID / instantiation token) and the state format, so a fresh instance, in this process or another, continues
  bit for bit and a state of another FMU or build is refused with a message (``StateError``), never a crash.
  What initialisation derives from the parameters (``derive``) is recomputed from the carried parameters;
- Python errors are logged through the FMI logger with fmi2Error and turned into an error status for the host
  instead of an exception escaping (``guarded``).

The module name is unique to this project (one interpreter serves all FMUs of a host process).
"""
import json
import math
import os
import re
import zlib
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Initial, Fmi2Status

PARAM = "parameter"
INPUT = "input"
OUTPUT = "output"
LOCAL = "local"

#: First word of a serialised state; the native loader checks the header line too (fmu_loader.c, check_state_bytes).
STATE_MAGIC = "HLTST-FMU-STATE"
#: Version of the state layout: bump it when the payload changes meaning (older states are then refused).
STATE_FORMAT = 1
#: Largest serialised state accepted [bytes] (a state is a few kB; bounds the work before parsing).
STATE_MAX_BYTES = 16 * 1024 * 1024
_GUID_RE = re.compile(r'\b(?:guid|instantiationToken)="([^"]*)"')


class StateError(ValueError):
    """A serialised or in-memory FMU state that this FMU cannot restore (another FMU or build, bad bytes)."""


def encode_state(state):
    """Bytes of a state dict: the header line ``HLTST-FMU-STATE <format> <guid> <length> <crc32>`` and the
    JSON payload (floats as shortest round-trip text: bit for bit, NaN and −0.0 included)."""
    payload = json.dumps(state, separators=(",", ":"), sort_keys=True).encode("utf-8")
    head = f"{STATE_MAGIC} {state['format']} {state['guid']} {len(payload)} {zlib.crc32(payload):08x}\n"
    return head.encode("ascii") + payload


def decode_state(data):
    """Inverse of ``encode_state``; raises ``StateError`` saying what is wrong (never anything else)."""
    try:
        data = bytes(data)
    except Exception as exc:
        raise StateError(f"a serialised state must be bytes, got {type(data).__name__}") from exc
    if len(data) > STATE_MAX_BYTES:
        raise StateError(f"serialised state of {len(data)} bytes exceeds the limit of {STATE_MAX_BYTES}")
    nl = data.find(b"\n", 0, 512)
    words = data[:nl].split(b" ") if nl > 0 else []
    if len(words) != 5 or words[0] != STATE_MAGIC.encode():
        raise StateError(f"not a state of an hltst-twin FMU (no '{STATE_MAGIC}' header line)")
    try:
        fmt, guid, length, crc = int(words[1]), words[2].decode("ascii"), int(words[3]), int(words[4], 16)
    except (ValueError, UnicodeDecodeError) as exc:
        raise StateError("malformed header line of the serialised state") from exc
    if fmt != STATE_FORMAT:
        raise StateError(f"state format {fmt}, this FMU reads format {STATE_FORMAT}")
    payload = data[nl + 1:]
    if len(payload) != length or zlib.crc32(payload) != crc:
        raise StateError(f"serialised state is truncated or corrupted ({len(payload)} payload bytes, header says "
                         f"{length}; or its CRC-32 differs)")
    try:
        state = json.loads(payload.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise StateError(f"the state's payload is not valid JSON: {exc}") from exc
    if not isinstance(state, dict) or state.get("guid") != guid:
        raise StateError("the state's payload does not match its header")
    return state


def _read_guid(resources):
    """The GUID (FMI 2.0) or instantiation token (FMI 3.0) of the FMU unpacked around ``resources``."""
    if not resources:
        return None
    try:
        with open(os.path.join(resources, os.pardir, "modelDescription.xml"), "rb") as f:
            head = f.read(65536).decode("utf-8", "replace")
    except OSError:
        return None
    m = _GUID_RE.search(head)
    return m.group(1) if m else None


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
        self._initialised = False   # True once setup ran (or a state of an initialised instance was restored)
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
        """Inverse of ``hidden_state`` (also into a fresh instance, after ``derive``)."""

    def derive(self):
        """Compute what the model needs from the parameters alone (geometry, parameter records). ``setup`` calls
        it; restoring a state calls it again from the state's parameters, in place of ``setup``."""

    # -- portable state (version-neutral: the FMI 2.0 glue is below, an FMI 3.0 slave calls the same) ----------
    def build_id(self):
        """This FMU's GUID / instantiation token, read once from the modelDescription.xml beside ``resources``
        (``model:<class>`` when there is none: then only the model name identifies the build)."""
        guid = getattr(self, "_build_id", None)
        if guid is None:
            guid = _read_guid(getattr(self, "resources", None)) or f"model:{type(self).__name__}"
            self._build_id = guid = guid.replace(" ", "_")
        return guid

    def state_dict(self):
        """The state as a JSON-able dict: everything a fresh instance of this build needs to continue."""
        values = {v.name: getattr(self, v.name) for v in self.vars.values()}
        return {"format": STATE_FORMAT, "guid": self.build_id(), "model": type(self).__name__,
                "initialised": bool(getattr(self, "_initialised", False)), "failed": self._failed,
                "variables": values, "hidden": self.hidden_state() if getattr(self, "_initialised", False) else {}}

    def state_bytes(self):
        """The serialised state (``encode_state`` of ``state_dict``)."""
        return encode_state(self.state_dict())

    def check_state(self, state):
        """Raise ``StateError`` unless ``state`` (a dict) is a complete state of this FMU's build."""
        if not isinstance(state, dict):
            raise StateError(f"not a state of an hltst-twin FMU (a {type(state).__name__})")
        if "__invalid__" in state:
            raise StateError(str(state["__invalid__"]))
        if state.get("format") != STATE_FORMAT:
            raise StateError(f"state format {state.get('format')!r}, this FMU reads format {STATE_FORMAT}")
        mine = self.build_id()
        if state.get("model") != type(self).__name__ or state.get("guid") != mine:
            raise StateError(f"state of another FMU or build ({state.get('model')!r}, GUID {state.get('guid')!r}); "
                             f"this is {type(self).__name__}, GUID {mine}")
        values = state.get("variables")
        names = self._integer_flags()
        if not isinstance(values, dict) or set(values) != set(names):
            raise StateError("the state's variables are not this FMU's variables")
        for name, integer in names.items():
            value = values[name]
            ok = (type(value) is int) if integer else (type(value) in (int, float))
            if not ok:
                raise StateError(f"state variable {name}: {type(value).__name__} is not "
                                 f"{'an Integer' if integer else 'a Real'}")
        if not isinstance(state.get("hidden"), dict) or not isinstance(state.get("initialised"), bool):
            raise StateError("the state's hidden part is missing")

    def apply_state(self, state):
        """Restore a dict from ``state_dict`` (checked first: nothing changes when ``check_state`` refuses it)."""
        self.check_state(state)
        integer = self._integer_flags()
        for name, value in state["variables"].items():
            setattr(self, name, int(value) if integer[name] else float(value))
        self._initialised = state["initialised"]
        failed = state.get("failed")
        self._failed = failed if isinstance(failed, str) else None
        if self._initialised:
            key = self._parameter_key()
            if key != getattr(self, "_derived_key", None):   # a rollback with the same parameters skips it
                self.derive()
                self._derived_key = key
            self.restore_hidden(state["hidden"])

    def _parameter_key(self):
        """The parameters' values as text (repr tells −0.0 from 0.0): what ``derive`` depends on."""
        return tuple((v.name, repr(getattr(self, v.name))) for v in self.vars.values()
                     if getattr(v.causality, "name", None) == "parameter")   # Fmi2Causality or pythonfmu3's

    def _integer_flags(self):
        """Variable name → whether it holds an integer (from the value's type: the same for pythonfmu's Integer
        and pythonfmu3's Int32/UInt64..., every variable being a plain attribute)."""
        flags = {}
        for v in self.vars.values():
            value = getattr(self, v.name)
            flags[v.name] = isinstance(value, int) and not isinstance(value, bool)
        return flags

    def restore_state(self, data):
        """Restore serialised bytes from ``state_bytes`` (raises ``StateError`` for a state it refuses)."""
        self.apply_state(decode_state(data))

    def refuse_state(self, exc):
        """Report a refused or failed restore through the FMI logger (error status). The FMI 2.0 glue cannot return
        an error status for it (the native loader refuses foreign and damaged states itself, before Python sees
        them), so the instance also fails its next doStep with this message: a host that missed the log does not
        continue from a state it did not ask for."""
        msg = f"{self.instance_name}: cannot restore the FMU state: {type(exc).__name__}: {exc}"
        self.log(msg, Fmi2Status.error)
        self._failed = msg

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
        """Store each value into its Real variable, any double in any mode (a non-Real reference raises). The
        native loader relies on this: it keeps a Set of references Python accepted before until the instance's
        next call (fmu_loader.c, "values one at a time"); tests/test_value_cache.py checks it."""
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
        self._initialised = True
        self._derived_key = self._parameter_key()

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

    # FMI 2.0 glue of pythonfmu 0.7 (its C++ holds the dict from _get_fmu_state as the fmi2FMUstate and calls
    # _fmu_state_to_bytes / _fmu_state_from_bytes on the class). A Python exception escaping any of these makes
    # pythonfmu release the instance and return fmi2Fatal, so none of them raises: a refused state is logged with
    # fmi2Error here, and the native loader returns fmi2Error for it (it checks the header line itself).
    def _get_fmu_state(self):
        return self.state_dict()

    def _set_fmu_state(self, state):
        try:
            self.apply_state(state)
        except Exception as exc:
            self.refuse_state(exc)

    @staticmethod
    def _fmu_state_to_bytes(state):
        try:
            return encode_state(state)
        except Exception as exc:   # not a dict of ours: bytes no FMU accepts (no header), never an exception
            return f"invalid state: {type(exc).__name__}: {exc}".encode("utf-8", "replace")

    @staticmethod
    def _fmu_state_from_bytes(data):
        try:
            return decode_state(data)
        except Exception as exc:
            return {"__invalid__": f"{exc}"}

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
