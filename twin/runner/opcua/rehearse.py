"""``twin rehearse --opcua``: a stand-in table on the network, for commissioning and for the tests.

Four HydraulicCylinder FMUs and the SwingTable FMU (the HLTST system without its Compensator: the set points
come from outside) on our master, paced at real time (``twin.cosim.pacing.Pacer``, the master's observer),
behind an OPC UA server (namespace ``urn:hltst-twin``):

    Objects/Table
      Setpoints/  len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm, len_roll_side2_mm, payload_kg
                  (Double, writable: the cylinders' length commands [mm] and the payload [kg]; read at each
                  sample; a value that is not finite or outside the end stops / [0, 100000] kg is ignored)
      len_pitch_side1_mm … len_roll_side2_mm, payload_kg, pitch_measured_deg, roll_measured_deg, time_s
                  (Double, published at ``rate_hz``, every value of a sample with one SourceTimestamp: the
                  start's wall clock + the simulated time)

node ids ``ns=<index of urn:hltst-twin>;s=Table.<name>`` (``Table.Setpoints.<name>`` for the set points): the node
map ``NODES`` for ``twin shadow --opcua`` (``nsu=urn:hltst-twin;s=Table.…``).

``--set`` takes scenario-style keys: ``plant.KEY`` (a scenario's [plant] section: contour errors, inclinometer,
seed; bounds of ``LIMITS``), ``start.payload_kg``, and a wear: ``wear.time_s`` with ``wear.delta_*_mm``, the
contour errors from that time on. FMU parameters are fixed once initialised, so the worn groove is a second
SwingTable instance with those errors, driven by the same cylinders from the start; from ``wear.time_s`` on the
server publishes its inclinometer instead of the first one's (the cylinders keep the first table's loads, which
differ by the wear's share of the radius, ~1e-4).
"""
from __future__ import annotations

import datetime as dt
import math
import threading
import time
from dataclasses import asdict, dataclass, field

from ..inputs.data import DataError
from .endpoint import Endpoint, Security
from .server import NAMESPACE, ServerThread

SETPOINTS = ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm", "payload_kg")
PUBLISHED = ("time_s", "len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm",
             "payload_kg", "pitch_measured_deg", "roll_measured_deg")
WEAR_KEYS = ("delta_pitch_side1_mm", "delta_pitch_side2_mm", "delta_roll_side1_mm", "delta_roll_side2_mm")
#: the node map of a rehearsal for ``twin shadow --opcua`` (NODES.toml's [nodes])
NODES = {c: f"nsu={NAMESPACE};s=Table.{c}" for c in PUBLISHED}
STEP_S = 0.001


@dataclass
class RehearsalSettings:
    plant: dict = field(default_factory=dict)        # PlantParams overrides
    wear: dict = field(default_factory=dict)         # time_s and delta_*_mm
    payload_kg: float = 0.0
    rate_hz: float = 100.0
    step_s: float = STEP_S

    @property
    def steps_per_sample(self) -> int:
        return round(1.0 / (self.rate_hz * self.step_s))

    def wear_text(self) -> str:
        changes = ", ".join(f"{k} {v:+g} mm" for k, v in self.wear.items() if k != "time_s")
        return f"wear at t = {self.wear['time_s']:g} s: {changes}"


def parse_sets(sets: list[str], table, rate_hz: float) -> RehearsalSettings:
    """``--set KEY=VALUE`` items and ``--rate``; DataError naming the item."""
    from ..inputs.scenario import LIMITS

    if (msg := LIMITS["rehearse --rate"].problem(rate_hz)):
        raise DataError(f"--rate: {msg}")
    s = RehearsalSettings(rate_hz=float(rate_hz))
    plant_keys = set(asdict(table.plant_params()))
    for item in sets:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep:
            raise DataError(f"--set {item!r}: not KEY=VALUE")
        try:
            value = float(raw)
        except ValueError:
            raise DataError(f"--set {key}: {raw.strip()!r} is not a number") from None
        section, _, name = key.partition(".")
        if section == "plant" and name in plant_keys:
            lim = LIMITS.get(key)
            if name in ("pulleys_per_side", "seed"):
                if value != int(value):
                    raise DataError(f"--set {key}: must be an integer, got {raw.strip()}")
                value = int(value)
            if lim is not None and (msg := lim.problem(value)):
                raise DataError(f"--set {key}: {msg}")
            s.plant[name] = value
        elif section == "wear" and (name in WEAR_KEYS or name == "time_s"):
            lim = LIMITS["rehearse wear.time_s"] if name == "time_s" else LIMITS[f"plant.{name}"]
            if (msg := lim.problem(value)):
                raise DataError(f"--set {key}: {msg}")
            s.wear[name] = value
        elif key == "start.payload_kg":
            if (msg := LIMITS["load.payload_kg"].problem(value)):
                raise DataError(f"--set {key}: {msg}")
            s.payload_kg = value
        else:
            raise DataError(f"--set {key}: unknown; known: plant.<{', '.join(sorted(plant_keys))}>, wear.time_s, "
                            f"wear.<{', '.join(WEAR_KEYS)}>, start.payload_kg")
    if s.wear and ("time_s" not in s.wear or len(s.wear) < 2):
        raise DataError("--set wear.*: a wear needs wear.time_s and at least one wear.delta_*_mm")
    if abs(s.steps_per_sample * s.rate_hz * s.step_s - 1.0) > 1e-9:
        raise DataError(f"--rate {rate_hz:g}: a sample must be a whole number of the master's {s.step_s * 1e3:g} ms "
                        f"steps (e.g. 1000, 500, 250, 200, 100, 50 Hz)")
    try:
        table.plant_params(**s.plant)
    except ValueError as exc:
        raise DataError(f"--set: {exc}") from None
    return s


class Rehearsal:
    """The stand-in table: ``start()`` builds the system and the server, ``run(duration_s)`` paces it until the
    duration (0: forever) or SIGINT/SIGTERM, ``stop()``, ``status()``."""

    def __init__(self, endpoint: Endpoint, security: Security, table, settings: RehearsalSettings, fmus: dict,
                 warn=print):
        self.endpoint, self.security, self.table, self.settings, self.fmus = endpoint, security, table, settings, fmus
        self.warn = warn
        self.thread = self.master = self.pacer = None
        self.nodes = {}
        self.samples = 0
        self.ignored_setpoints = 0
        self.worn = False

    def _system(self):
        from ...cosim.master import Master
        from ...cosim.ssp import Component, Connection, SystemDescription
        from ...fmu.ssp import CYLINDERS, parameter_bindings

        plant = self.table.plant_params(**self.settings.plant)
        bind = parameter_bindings(plant, table=self.table)
        comps = {c: Component(c, self.fmus["HydraulicCylinder"], {}) for c in CYLINDERS}
        comps["table"] = Component("table", self.fmus["SwingTable"], {})
        params = {c: dict(bind[c]) for c in CYLINDERS}
        params["table"] = {k: v for k, v in bind["table"].items() if k != "payload_kg"}
        params["table"].update(asdict(plant))
        tables = ["table"]
        if self.settings.wear:
            comps["table_worn"] = Component("table_worn", self.fmus["SwingTable"], {})
            params["table_worn"] = {**params["table"], **{k: v for k, v in self.settings.wear.items()
                                                          if k != "time_s"}}
            tables.append("table_worn")
        conns = []
        for inst, (layer, side) in CYLINDERS.items():
            for t in tables:
                conns.append(Connection(inst, "length_mm", t, f"len_{layer}_side{side}_mm"))
            conns.append(Connection("table", f"force_{layer}_side{side}_N", inst, "load_N"))
        system = SystemDescription("rehearsal", comps, conns, self.settings.step_s)
        m = Master(system, step_s=self.settings.step_s, order=[*CYLINDERS, *tables], parameters=params)
        return m, tables

    def start(self) -> None:
        from asyncua import ua

        from ...cosim.pacing import Pacer
        from ...fmu.ssp import CYLINDERS

        self.master, self.tables = self._system()
        m = self.master
        self.pacer = Pacer(1.0, warn=lambda msg: self.warn(f"twin: {msg}"))
        starts = {}
        for inst, (layer, side) in CYLINDERS.items():
            starts[f"len_{layer}_side{side}_mm"] = float(m.parameters[inst]["length_start_mm"])
        starts["payload_kg"] = self.settings.payload_kg
        self._cyl = {f"len_{layer}_side{side}_mm": inst for inst, (layer, side) in CYLINDERS.items()}
        nodes = self.nodes

        async def setup(server, ns):
            obj = await server.nodes.objects.add_object(ua.NodeId("Table", ns), ua.QualifiedName("Table", ns))
            sp = await obj.add_object(ua.NodeId("Table.Setpoints", ns), ua.QualifiedName("Setpoints", ns))
            for name in SETPOINTS:
                v = await sp.add_variable(ua.NodeId(f"Table.Setpoints.{name}", ns), ua.QualifiedName(name, ns),
                                          ua.Variant(starts[name], ua.VariantType.Double))
                await v.set_writable()
                nodes[f"set.{name}"] = v
            for name in PUBLISHED:
                nodes[name] = await obj.add_variable(ua.NodeId(f"Table.{name}", ns), ua.QualifiedName(name, ns),
                                                     ua.Variant(math.nan, ua.VariantType.Double))

        self.thread = ServerThread(self.endpoint, self.security, setup, name="hltst-twin rehearsal")
        self.thread.start()
        m.initialize()
        for name, inst in self._cyl.items():
            m.set_input(inst, "length_cmd_mm", starts[name])
        for t in self.tables:
            m.set_input(t, "payload_kg", starts["payload_kg"])
        self._setpoints = dict(starts)
        self._idx = {name: m.index(inst, "length_mm") for name, inst in self._cyl.items()}
        self._incl = {t: (m.index(t, "pitch_measured_rad"), m.index(t, "roll_measured_rad")) for t in self.tables}

    def _read_setpoints(self) -> None:
        srv = self.thread.server
        for name in SETPOINTS:
            dv = srv.read_attribute_value(self.nodes[f"set.{name}"].nodeid)
            v = dv.Value.Value if dv.Value is not None else None
            if v == self._setpoints[name]:
                continue
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if ok and name != "payload_kg":
                g = self.table.layers["pitch" if "pitch" in name else "roll"]
                ok = g.end_stop_min_mm <= v <= g.end_stop_max_mm
            elif ok:
                ok = 0.0 <= v <= 1e5
            if not ok:
                self.ignored_setpoints += 1
                continue
            self._setpoints[name] = float(v)
            if name == "payload_kg":
                for t in self.tables:
                    self.master.set_input(t, "payload_kg", float(v))
            else:
                self.master.set_input(self._cyl[name], "length_cmd_mm", float(v))

    def _publish(self, wall0) -> None:
        m = self.master
        t = m.time_s
        src = self.tables[-1] if self.worn else "table"
        ip, ir = self._incl[src]
        v = m.values
        values = {"time_s": t, **{name: v[i] for name, i in self._idx.items()},
                  "payload_kg": self._setpoints["payload_kg"], "pitch_measured_deg": math.degrees(v[ip]),
                  "roll_measured_deg": math.degrees(v[ir])}
        ts = wall0 + dt.timedelta(microseconds=round(t * 1e6))
        self.samples += 1
        self.thread.run(self._write(values, ts))

    async def _write(self, values: dict, ts) -> None:
        from asyncua import ua

        iserver = self.thread.server.iserver
        for name, value in values.items():
            await iserver.write_attribute_value(self.nodes[name].nodeid, ua.DataValue(
                ua.Variant(float(value), ua.VariantType.Double), SourceTimestamp=ts, ServerTimestamp=ts))

    def run(self, duration_s: float = 0.0) -> str:
        import signal

        stopped = []
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda signum, frame: stopped.append(signal.Signals(signum).name))
        m = self.master
        n = self.settings.steps_per_sample
        wear_t = self.settings.wear.get("time_s")
        wall0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0) + dt.timedelta(seconds=1)
        time.sleep(max(0.0, (wall0 - dt.datetime.now(dt.timezone.utc)).total_seconds()))   # stamps on the second
        m.observers = [self.pacer]
        self.pacer.on_start(m)              # the pace starts now (the set-up is not simulated time)
        end_steps = round(duration_s / m.step_s) if duration_s > 0 else None
        try:
            self._publish(wall0)
            while not stopped and (end_steps is None or m.step_index < end_steps):
                self._read_setpoints()
                for _ in range(n):
                    m.step()
                if wear_t is not None and not self.worn and m.time_s >= wear_t - 1e-9:
                    self.worn = True
                self._publish(wall0)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return stopped[0] if stopped else f"{duration_s:g} s simulated"

    def stop(self) -> None:
        if self.master is not None:
            self.master.terminate("ok")
        if self.thread is not None:
            self.thread.stop()

    def status(self) -> dict:
        st = self.pacer.status() if self.pacer is not None else {}
        return {"samples": self.samples, "rate_hz": self.settings.rate_hz, "ignored_setpoints": self.ignored_setpoints,
                "worn": self.worn, "wear": self.settings.wear or None, **st}
