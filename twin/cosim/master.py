"""A fixed-step FMI 2.0 / FMI 3.0 co-simulation master on fmpy's low-level ``FMU2Slave`` / ``FMU3Slave``.

Knows FMI, not the table. Per communication step and instance, in the Gauss–Seidel order given:
one ``fmi2SetReal`` of the instance's Real inputs (from the latest outputs of the instances they are connected
to, or from values set with ``set_input``), one ``fmi2DoStep``, one ``fmi2GetReal`` of every Real variable
that is not a parameter (inputs, outputs, locals), straight into a preallocated numpy array. All value-reference
and value buffers are allocated once; the raw FMI functions of each shared library are called through ctypes.

Each FMU runs in its own FMI version (read from its model description): FMI 2.0 through fmi2SetReal,
fmi2DoStep, fmi2GetReal; FMI 3.0 through fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64 (Float64 is FMI 3.0's Real).

Observers get ``on_start(master)``, ``on_step(master)`` after every step and ``on_end(master, status)``;
``master.values`` holds every recorded variable (see ``master.layout``).
"""
from __future__ import annotations

import ctypes
import operator
import shutil
import tempfile
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2CallbackAllocateMemoryTYPE, \
    fmi2CallbackFreeMemoryTYPE
from fmpy.fmi2 import calloc as _calloc, free as _free
from fmpy.fmi3 import FMU3Slave

from .ssp import SystemDescription
from ..errors import RunError

FMI_STATUS = {0: "fmi2OK", 1: "fmi2Warning", 2: "fmi2Discard", 3: "fmi2Error", 4: "fmi2Fatal", 5: "fmi2Pending"}
FMI3_STATUS = {0: "fmi3OK", 1: "fmi3Warning", 2: "fmi3Discard", 3: "fmi3Error", 4: "fmi3Fatal"}
#: the floating-point type's name in fmpy's model description, per FMI version
REAL_TYPES = ("Real", "Float64")
_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_uint_p = ctypes.POINTER(ctypes.c_uint)


class FMIError(RunError, RuntimeError):
    """An FMU call failed; carries the instance, the FMI function, the status and the simulation time."""

    def __init__(self, instance: str, function: str, status: int, time_s: float, messages: list[str]):
        self.instance, self.function, self.status, self.time_s = instance, function, status, time_s
        self.messages = messages
        last = f": {messages[-1]}" if messages else ""
        names = FMI3_STATUS if function.startswith("fmi3") else FMI_STATUS
        super().__init__(f"{instance}: {function} returned {names.get(status, status)} at t={time_s:.6f} s{last}")


@dataclass
class LogMessage:
    instance: str
    status: int
    category: str
    message: str
    time_s: float


@dataclass
class Instance:
    """One FMU instance and its preallocated buffers."""

    name: str
    slave: object                 # fmpy's FMU2Slave or FMU3Slave
    model_description: object
    vr: dict                      # variable name -> value reference
    types: dict                   # variable name -> "Real" | "Integer" | "Boolean" | "String"
    causality: dict               # variable name -> causality
    units: dict
    recorded: list                # names of the recorded Real variables, in buffer order
    offset: int = 0               # position of this instance's slice in master.values
    in_names: list = field(default_factory=list)   # the Real inputs: the connected ones first, then the external
    n_conn: int = 0               # how many of ``in_names`` are connected (gathered at every step)
    in_vrs: object = None
    in_buf: object = None
    in_src: object = None         # indices into master._sources for each input
    rec_vrs: object = None
    rec_ptr: object = None
    fmi: int = 2                  # FMI version of the FMU
    fn: dict = field(default_factory=dict)   # FMI function names for messages ("set", "get", "do", ...)


def _gather(src: list):
    """A function of a sequence returning the tuple of its items at the positions ``src``."""
    if len(src) > 1:
        return operator.itemgetter(*src)
    if src:
        return lambda seq, i=src[0]: (seq[i],)
    return lambda seq: ()


def _fmi_fn(dll, name, argtypes):
    f = getattr(dll, name)
    f.argtypes = argtypes
    f.restype = ctypes.c_int
    return f


_FN2 = {"instantiate": "fmi2Instantiate", "set": "fmi2SetReal", "get": "fmi2GetReal", "do": "fmi2DoStep",
        "enter": "fmi2EnterInitializationMode", "exit": "fmi2ExitInitializationMode",
        "get_state": "fmi2GetFMUstate", "set_state": "fmi2SetFMUstate"}
_FN3 = {"instantiate": "fmi3InstantiateCoSimulation", "set": "fmi3SetFloat64", "get": "fmi3GetFloat64",
        "do": "fmi3DoStep", "enter": "fmi3EnterInitializationMode", "exit": "fmi3ExitInitializationMode",
        "get_state": "fmi3GetFMUState", "set_state": "fmi3SetFMUState"}


def _fmi3_calls(dll):
    """fmi3SetFloat64, fmi3GetFloat64 and fmi3DoStep with the FMI 2.0 functions' signatures (value count =
    reference count: every variable is a scalar; DoStep's four outputs into buffers of this instance)."""
    vp, dp, size = ctypes.c_void_p, _c_double_p, ctypes.c_size_t
    set64 = _fmi_fn(dll, "fmi3SetFloat64", [vp, _c_uint_p, size, dp, size])
    get64 = _fmi_fn(dll, "fmi3GetFloat64", [vp, _c_uint_p, size, dp, size])
    # DoStep's four outputs: buffers kept alive by do_step's defaults, passed as plain addresses (c_void_p), which
    # ctypes converts faster than byref objects
    do = _fmi_fn(dll, "fmi3DoStep", [vp, ctypes.c_double, ctypes.c_double, ctypes.c_bool, vp, vp, vp, vp])
    flags, last = (ctypes.c_bool * 3)(), (ctypes.c_double * 1)()
    at, last_at = ctypes.addressof(flags), ctypes.addressof(last)

    def set_real(c, vrs, n, ptr):
        return set64(c, vrs, n, ptr, n)

    def get_real(c, vrs, n, ptr):
        return get64(c, vrs, n, ptr, n)

    def do_step(c, t, h, no_set_prior, event=at, terminate=at + 1, early=at + 2, last_time=last_at,
                _buffers=(flags, last)):
        return do(c, t, h, no_set_prior, event, terminate, early, last_time)

    return set_real, get_real, do_step


class Master:
    """Fixed-step co-simulation of an SSP system through fmpy."""

    def __init__(self, system: SystemDescription, step_s: float | None = None, order: list[str] | None = None,
                 parameters: dict | None = None, logging_on: bool = True, start_time_s: float = 0.0):
        self.system = system
        self.step_s = float(step_s or system.step_size_s or 1e-3)
        if not self.step_s > 0:
            raise ValueError(f"communication step must be > 0 s, got {self.step_s}")
        self.order = list(order or system.components)
        unknown = set(self.order) - set(system.components)
        if unknown:
            raise ValueError(f"order names unknown instances: {sorted(unknown)}")
        self.parameters = {name: dict(c.parameters) for name, c in system.components.items()}
        for inst, params in (parameters or {}).items():
            if inst not in self.parameters:
                raise ValueError(f"parameters given for unknown instance {inst!r}")
            self.parameters[inst].update(params)
        self.logging_on = logging_on
        self.messages: list[LogMessage] = []
        self.observers: list = []
        self.time_s = float(start_time_s)
        self.time_offset_s = 0.0      # added to the time observers log (several sessions on one time line)
        self.step_index = 0
        self.instances: dict[str, Instance] = {}
        self._tmpdirs: list[str] = []
        #: removes the unpacked FMUs: at ``terminate``, or when the master is collected or the interpreter exits
        #: without one (a host that never terminates, an exception before it), so no run leaves them in /tmp
        self._removers: list[weakref.finalize] = []
        self._callbacks = None
        self._terminated = False
        self._load()

    # -- setup ----------------------------------------------------------------------------------------
    def _make_callbacks(self):
        def logger(env, instance_name, status, category, message):
            self.messages.append(LogMessage((instance_name or b"").decode(errors="replace"), int(status),
                                            (category or b"").decode(errors="replace"),
                                            (message or b"").decode(errors="replace"), self.time_s))

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(_calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(_free)
        return cb

    def _load(self) -> None:
        self._callbacks = self._make_callbacks()
        extracted: dict[Path, tuple] = {}
        for name in self.order:
            comp = self.system.components[name]
            if comp.fmu_path not in extracted:
                md = read_model_description(str(comp.fmu_path))
                d = tempfile.mkdtemp(prefix=f"twin-{md.modelName}-")
                self._tmpdirs.append(d)
                self._removers.append(weakref.finalize(self, shutil.rmtree, d, True))
                extract(str(comp.fmu_path), d)
                extracted[comp.fmu_path] = (md, d)
            md, d = extracted[comp.fmu_path]
            fmi = 3 if str(md.fmiVersion).startswith("3") else 2
            cls = FMU3Slave if fmi == 3 else FMU2Slave
            slave = cls(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                        instanceName=name)
            vr = {v.name: v.valueReference for v in md.modelVariables}
            types = {v.name: v.type for v in md.modelVariables}
            causality = {v.name: v.causality for v in md.modelVariables}
            units = {v.name: (v.unit or (v.declaredType.unit if v.declaredType else None)) for v in md.modelVariables}
            recorded = [v.name for v in md.modelVariables
                        if v.type in REAL_TYPES and v.causality in ("input", "output", "local")]
            self.instances[name] = Instance(name, slave, md, vr, types, causality, units, recorded, fmi=fmi,
                                            fn=_FN3 if fmi == 3 else _FN2)
        # layout of the recorded values, then the external inputs
        offset = 0
        self.layout: dict[str, tuple[int, list[str]]] = {}
        for name in self.order:
            inst = self.instances[name]
            inst.offset = offset
            self.layout[name] = (offset, inst.recorded)
            offset += len(inst.recorded)
        self.n_recorded = offset
        connected = {}
        for c in self.system.connections:
            src = self.instances[c.start_element]
            if c.start_connector not in src.recorded:
                raise ValueError(f"connection source {c.start_element}.{c.start_connector} is not a Real output")
            dst = self.instances[c.end_element]
            if dst.causality.get(c.end_connector) != "input":
                raise ValueError(f"connection target {c.end_element}.{c.end_connector} is not an input")
            connected[(c.end_element, c.end_connector)] = src.offset + src.recorded.index(c.start_connector)
        ext_index = {}
        for name in self.order:
            inst = self.instances[name]
            inputs = [n for n in inst.recorded if inst.causality[n] == "input"]
            inst.in_names = [n for n in inputs if (name, n) in connected] + [n for n in inputs
                                                                            if (name, n) not in connected]
            inst.n_conn = sum((name, n) in connected for n in inputs)
            src_idx = []
            for n in inst.in_names:
                if (name, n) in connected:
                    src_idx.append(connected[(name, n)])
                else:
                    ext_index[(name, n)] = self.n_recorded + len(ext_index)
                    src_idx.append(ext_index[(name, n)])
            inst.in_src = np.array(src_idx, dtype=np.intp)
        self.external = ext_index                                  # (instance, input) -> index in _sources
        self._sources = np.zeros(self.n_recorded + len(ext_index))  # recorded values followed by external inputs
        self.values = self._sources[: self.n_recorded]              # a view: what observers read
        self._sources_mv = memoryview(self._sources)
        base = self._sources.ctypes.data
        for inst in self.instances.values():
            n_in = len(inst.in_names)
            inst.in_vrs = (ctypes.c_uint * n_in)(*[inst.vr[n] for n in inst.in_names])
            inst.in_buf = (ctypes.c_double * n_in)()
            src = inst.in_src.tolist()
            inst.in_gather = _gather(src)                   # every input (initialisation, restore)
            inst.conn_gather = _gather(src[:inst.n_conn])   # the connected ones: every step
            inst.rec_vrs = (ctypes.c_uint * len(inst.recorded))(*[inst.vr[n] for n in inst.recorded])
            inst.rec_ptr = ctypes.cast(base + 8 * inst.offset, _c_double_p)
            dll = inst.slave.dll
            if inst.fmi == 3:
                inst._set, inst._get, inst._do = _fmi3_calls(dll)
            else:
                inst._set = _fmi_fn(dll, "fmi2SetReal", [ctypes.c_void_p, _c_uint_p, ctypes.c_size_t, _c_double_p])
                inst._get = _fmi_fn(dll, "fmi2GetReal", [ctypes.c_void_p, _c_uint_p, ctypes.c_size_t, _c_double_p])
                inst._do = _fmi_fn(dll, "fmi2DoStep", [ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                                                       ctypes.c_int])
            inst._in_ptr = ctypes.cast(inst.in_buf, _c_double_p)
            inst.n_in, inst.n_rec = n_in, len(inst.recorded)
        self._ordered = [self.instances[n] for n in self.order]
        # an external input's slot in its instance's input buffer: ``set_input`` writes it there and in _sources
        self._ext_slot = {key: (self.instances[key[0]].in_buf, self.instances[key[0]].in_names.index(key[1]))
                          for key in ext_index}
        self._plan = None   # per instance, what ``step`` needs, as one tuple (after ``initialize``: the components)

    def _check(self, inst: Instance, function: str, status: int) -> None:
        if status > 1:
            msgs = [m.message for m in self.messages if m.instance == inst.name]
            raise FMIError(inst.name, function, status, self.time_s, msgs)

    def _call(self, inst: Instance, function: str, fn, *args):
        try:
            fn(*args)
        except Exception as exc:  # fmpy raises FMICallException on a bad status
            msgs = [m.message for m in self.messages if m.instance == inst.name]
            status = getattr(exc, "status", 3)
            raise FMIError(inst.name, function, status, self.time_s, msgs or [str(exc)]) from None

    def _log3(self, instance: str):
        """An FMI 3.0 logMessage callback for ``instance`` (FMI 3.0 passes no instance name: each has its own)."""
        def log(env, status, category, message):
            self.messages.append(LogMessage(instance, int(status), (category or b"").decode(errors="replace"),
                                            (message or b"").decode(errors="replace"), self.time_s))
        return log

    def initialize(self) -> None:
        """Instantiate every FMU, apply parameters and start values, and initialise."""
        for name in self.order:
            inst = self.instances[name]
            fn = inst.fn
            if inst.fmi == 3:
                self._call(inst, fn["instantiate"], inst.slave.instantiate, False, self.logging_on, False, False,
                           self._log3(name))
                self._call(inst, fn["enter"], inst.slave.enterInitializationMode, None, self.time_s)
            else:
                self._call(inst, fn["instantiate"], inst.slave.instantiate, False, self._callbacks, self.logging_on)
                self._call(inst, "fmi2SetupExperiment", inst.slave.setupExperiment, None, self.time_s)
                self._call(inst, fn["enter"], inst.slave.enterInitializationMode)
            for pname, value in self.parameters[name].items():
                if pname not in inst.vr:
                    raise ValueError(f"{name}: no variable {pname!r} in {inst.model_description.modelName}")
                self._set_any(inst, pname, value)
        # external inputs start from the values bound as parameters/start values
        for (name, var), idx in self.external.items():
            inst = self.instances[name]
            get = inst.slave.getFloat64 if inst.fmi == 3 else inst.slave.getReal
            self._sources[idx] = get([inst.vr[var]])[0]
        for name in self.order:
            inst = self.instances[name]
            self._exchange_inputs(inst)
            self._call(inst, inst.fn["exit"], inst.slave.exitInitializationMode)
            self._check(inst, inst.fn["get"], inst._get(inst.slave.component, inst.rec_vrs, len(inst.recorded),
                                                        inst.rec_ptr))
        self._plan = None
        for obs in self.observers:
            obs.on_start(self)

    def _set_any(self, inst: Instance, name: str, value) -> None:
        t = inst.types[name]
        vr = [inst.vr[name]]
        if inst.fmi == 3:
            self._set_any3(inst, t, vr, value)
        elif t == "Real":
            self._call(inst, "fmi2SetReal", inst.slave.setReal, vr, [float(value)])
        elif t == "Integer":
            self._call(inst, "fmi2SetInteger", inst.slave.setInteger, vr, [int(value)])
        elif t == "Boolean":
            self._call(inst, "fmi2SetBoolean", inst.slave.setBoolean, vr, [bool(value)])
        else:
            self._call(inst, "fmi2SetString", inst.slave.setString, vr, [str(value)])

    def _set_any3(self, inst: Instance, t: str, vr: list, value) -> None:
        s = inst.slave
        if t in ("Float64", "Float32"):
            self._call(inst, f"fmi3Set{t}", getattr(s, f"set{t}"), vr, [float(value)])
        elif t in ("Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64"):
            self._call(inst, f"fmi3Set{t}", getattr(s, f"set{t}"), vr, [int(value)])
        elif t == "Boolean":
            self._call(inst, "fmi3SetBoolean", s.setBoolean, vr, [bool(value)])
        elif t == "String":
            self._call(inst, "fmi3SetString", s.setString, vr, [str(value)])
        else:
            raise ValueError(f"{inst.name}: cannot set a {t} variable")

    def _exchange_inputs(self, inst: Instance) -> None:
        n = len(inst.in_names)
        if n:
            inst.in_buf[:] = inst.in_gather(self._sources_mv)
            self._check(inst, inst.fn["set"], inst._set(inst.slave.component, inst.in_vrs, n, inst._in_ptr))

    # -- running --------------------------------------------------------------------------------------
    def set_input(self, instance: str, variable: str, value: float) -> None:
        """Set an unconnected Real input; it is passed to the FMU at the next step (with every input of that
        instance: the connected ones are gathered at each step, an external one is kept where this puts it)."""
        try:
            idx = self.external[(instance, variable)]
        except KeyError:
            raise KeyError(f"{instance}.{variable} is not an unconnected Real input") from None
        self._sources[idx] = value
        buf, pos = self._ext_slot[(instance, variable)]
        buf[pos] = self._sources[idx]

    def index(self, instance: str, variable: str) -> int:
        """Position of a recorded variable in ``values``."""
        inst = self.instances[instance]
        return inst.offset + inst.recorded.index(variable)

    def get(self, instance: str, variable: str) -> float:
        return float(self.values[self.index(instance, variable)])

    def _step_plan(self) -> list[tuple]:
        """Per instance in order: (instance, component, input count, input buffer, gather, fmi2SetReal, input value
        references, input pointer, fmi2DoStep, fmi2GetReal, recorded value references and count, record pointer) —
        read once instead of a dozen attribute look-ups per instance and step."""
        return [(inst, inst.slave.component, inst.n_in, inst.n_conn, inst.in_buf, inst.conn_gather, inst._set,
                 inst.in_vrs, inst._in_ptr, inst._do, inst._get, inst.rec_vrs, inst.n_rec, inst.rec_ptr)
                for inst in self._ordered]

    def step(self) -> None:
        """One communication step, Gauss–Seidel over ``order``."""
        t, h = self.time_s, self.step_s
        mv = self._sources_mv
        plan = self._plan
        if plan is None:   # built at the first step (``initialize`` sets the components and resets it)
            plan = self._plan = self._step_plan()
        for (inst, comp, n, n_conn, buf, gather, set_real, in_vrs, in_ptr, do_step, get_real, rec_vrs, n_rec,
             rec_ptr) in plan:
            if n:
                if n_conn:
                    buf[:n_conn] = gather(mv)   # the external inputs are in place (``set_input``)
                status = set_real(comp, in_vrs, n, in_ptr)
                if status > 1:
                    self._check(inst, inst.fn["set"], status)
            status = do_step(comp, t, h, 1)
            if status > 1:
                self._check(inst, inst.fn["do"], status)
            status = get_real(comp, rec_vrs, n_rec, rec_ptr)
            if status > 1:
                self._check(inst, inst.fn["get"], status)
        self.step_index += 1
        self.time_s = self.step_index * h
        for obs in self.observers:
            obs.on_step(self)

    def emit(self, level: str, message: str) -> None:
        """Pass a run event (move start, settled, fault, mode change …) to the observers that take events."""
        for obs in self.observers:
            on_event = getattr(obs, "on_event", None)
            if on_event is not None:
                on_event(self, level, message)

    def run(self, n_steps: int) -> None:
        for _ in range(n_steps):
            self.step()

    # -- rollback -------------------------------------------------------------------------------------
    def save_state(self) -> dict:
        """Snapshot every instance's FMU state and the master's own state."""
        states = {}
        for name, inst in self.instances.items():
            try:
                states[name] = inst.slave.getFMUState() if inst.fmi == 3 else inst.slave.getFMUstate()
            except Exception as exc:
                raise FMIError(name, inst.fn["get_state"], getattr(exc, "status", 3), self.time_s,
                               [str(exc)]) from None
        return {"fmu": states, "time": self.time_s, "step": self.step_index, "sources": self._sources.copy()}

    def restore_state(self, snapshot: dict) -> None:
        """Roll every instance and the master back to ``snapshot``."""
        for name, st in snapshot["fmu"].items():
            inst = self.instances[name]
            self._call(inst, inst.fn["set_state"], inst.slave.setFMUState if inst.fmi == 3 else inst.slave.setFMUstate,
                       st)
        self.time_s, self.step_index = snapshot["time"], snapshot["step"]
        self._sources[:] = snapshot["sources"]
        for inst in self._ordered:   # the external inputs' slots too
            if inst.n_in:
                inst.in_buf[:] = inst.in_gather(self._sources_mv)

    def free_state(self, snapshot: dict) -> None:
        for name, st in snapshot["fmu"].items():
            try:
                slave = self.instances[name].slave
                (slave.freeFMUState if self.instances[name].fmi == 3 else slave.freeFMUstate)(st)
            except Exception:
                pass

    # -- shutdown -------------------------------------------------------------------------------------
    def terminate(self, status: str = "ok") -> None:
        """Terminate and free every instance (also after an error); notify observers once."""
        if self._terminated:
            return
        self._terminated = True
        for obs in self.observers:
            try:
                obs.on_end(self, status)
            except Exception:
                pass
        for inst in self.instances.values():
            if inst.slave.component is None:
                continue
            try:
                inst.slave.terminate()
            except Exception:
                pass
            try:
                inst.slave.freeInstance()
            except Exception:
                pass
        for remove in self._removers:
            remove()      # once: a finalizer that has run is dead

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.terminate("error" if exc_type else "ok")


class SettleDetector:
    """True once every watched signal has stayed within ±threshold for ``dwell_steps`` consecutive steps."""

    def __init__(self, indices, threshold: float, dwell_steps: int):
        self.indices = np.asarray(indices, dtype=np.intp)
        self.threshold = float(threshold)
        self.dwell_steps = int(dwell_steps)
        self.count = 0

    def reset(self) -> None:
        self.count = 0

    def update(self, values: np.ndarray) -> bool:
        if np.max(np.abs(values[self.indices])) < self.threshold:
            self.count += 1
        else:
            self.count = 0
        return self.count >= self.dwell_steps
