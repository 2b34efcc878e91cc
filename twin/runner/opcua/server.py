"""The twin as an OPC UA server (asyncua) for a table's controller and its HMI: ``twin serve --opcua``.

Address space, in the namespace ``NAMESPACE`` (browse names; node ids ``ns=<its index>;s=HLTST`` and
``s=HLTST.<path>``, e.g. ``s=HLTST.Commands``, ``s=HLTST.Model.DeltaR4_mm``):

    Objects/HLTST
      Commands(pitch_deg, roll_deg, payload_kg) -> (len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm,
                                                    len_roll_side2_mm)
      Predict(len_pitch_side1_mm, len_pitch_side2_mm, len_roll_side1_mm, len_roll_side2_mm, payload_kg)
                                                 -> (pitch_deg, roll_deg)
      LastRefusal                  String: why the last call was refused ("" after a call that was not)
      Model/  Table, Source, Kind, Mode  (String); DeltaR4_mm, DeltaR5_mm (Double);
              DeltaR4_CI95_mm, DeltaR5_CI95_mm (Double[2]: the 95 % interval), Compliance_mm_per_kg (Double)
      Shadow/ (with ``twin shadow --opcua … --serve-opcua``) Samples (UInt64), Time_s, PitchMeasured_deg,
              PitchPredicted_deg, PitchResidual_deg, RollMeasured_deg, RollPredicted_deg, RollResidual_deg
              (Double; one write per sample, SourceTimestamp = the sample's), DeltaR4_mm, DeltaR5_mm (the latest
              window estimate), DriftEvents (UInt32), LastDriftEvent (String: the event line), LastDriftParameter
              (String), LastDriftTo_mm (Double)

``Commands`` computes exactly ``twin commands``' numbers (``field.commands.command_rows``, the same mode and
model); a target beyond the working range, or whose command leaves the end stops, gives the status
BadOutOfRange with the reason in the offending argument's diagnostic (AdditionalInfo) and in ``LastRefusal``;
arguments that are not finite numbers give BadInvalidArgument. ``Predict`` is the identified table's plant model
(``twin.core.plant.pose_rad``, as ``twin commands``' predicted pose) at the given lengths and payload. No call
raises out of the server: a defect gives BadInternalError.

``ServerThread`` runs a server in a thread with its own event loop: ``start()`` returns once it listens (or
raises), ``run(coro)`` runs a coroutine on its loop from another thread, ``stop()`` ends it.
"""
from __future__ import annotations

import asyncio
import math
import threading

from ..inputs.data import DataError
from .endpoint import Endpoint, Security, apply_server_security

NAMESPACE = "urn:hltst-twin"
#: a server that does not listen within this [s] is an error
START_TIMEOUT_S = 15.0


class ServerThread:
    """An asyncua ``Server`` at ``endpoint`` in a thread; ``setup(server, ns)`` (a coroutine function) builds its
    address space before it starts listening."""

    def __init__(self, endpoint: Endpoint, security: Security, setup, name: str = "hltst-twin"):
        self.endpoint, self.security, self.setup, self.name = endpoint, security, setup, name
        self.loop = None
        self.server = None
        self.ns = None
        self._ready = threading.Event()
        self._done = None
        self._error = None
        self._thread = None

    def start(self) -> None:
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="opcua-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise RuntimeError(f"{self.endpoint.url}: the OPC UA server did not start within {START_TIMEOUT_S:g} s")
        if self._error is not None:
            raise self._error

    async def _main(self) -> None:
        from asyncua import Server

        self.loop = asyncio.get_running_loop()
        self._done = asyncio.Event()
        try:
            server = self.server = Server()
            await server.init()
            server.set_server_name(self.name)
            server.set_endpoint(self.endpoint.url)
            await apply_server_security(server, self.security)
            self.ns = await server.register_namespace(NAMESPACE)
            await self.setup(server, self.ns)
            await server.start()
        except OSError as exc:
            self._error = DataError(f"{self.endpoint.url}: cannot listen: {exc.strerror or exc}")
            self._ready.set()
            return
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            await self._done.wait()
        finally:
            try:
                await asyncio.wait_for(server.stop(), 5.0)
            except BaseException:
                pass

    def run(self, coro, timeout_s: float | None = None):
        """Run ``coro`` on the server's loop; with ``timeout_s`` wait for its result."""
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout_s) if timeout_s is not None else fut

    def stop(self) -> None:
        if self.loop is not None and self._done is not None:
            try:
                self.loop.call_soon_threadsafe(self._done.set)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10.0)


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def _refused(code, n_inputs: int, bad: int | None, reason: str):
    """A CallMethodResult with ``code`` and the reason on input ``bad`` (every input when None)."""
    from asyncua import ua

    res = ua.CallMethodResult()
    res.StatusCode = ua.StatusCode(code)
    res.InputArgumentResults = [ua.StatusCode(code if bad is None or i == bad else ua.StatusCodes.Good)
                                for i in range(n_inputs)]
    res.InputArgumentDiagnosticInfos = [ua.DiagnosticInfo(AdditionalInfo=reason) if bad is None or i == bad
                                        else ua.DiagnosticInfo() for i in range(n_inputs)]
    return res


async def add_hltst(server, ns: int, model, mode: str = "compensated") -> dict:
    """Objects/HLTST with Commands, Predict, LastRefusal and Model/ (see the module docstring); returns the
    nodes by name."""
    from asyncua import ua

    from ...core.plant import pose_rad
    from ..field.commands import SETPOINT_COLUMNS, command_rows

    def nid(path):
        return ua.NodeId(f"HLTST.{path}", ns)

    hltst = await server.nodes.objects.add_object(ua.NodeId("HLTST", ns), ua.QualifiedName("HLTST", ns))
    nodes = {"HLTST": hltst}
    refusal = await hltst.add_variable(nid("LastRefusal"), ua.QualifiedName("LastRefusal", ns),
                                       ua.Variant("", ua.VariantType.String))
    nodes["LastRefusal"] = refusal
    iserver = server.iserver

    async def refuse(code, n, bad, reason):
        await iserver.write_attribute_value(refusal.nodeid, ua.DataValue(ua.Variant(reason, ua.VariantType.String)))
        return _refused(code, n, bad, reason)

    async def ok(outputs):
        await iserver.write_attribute_value(refusal.nodeid, ua.DataValue(ua.Variant("", ua.VariantType.String)))
        return [ua.Variant(float(v), ua.VariantType.Double) for v in outputs]

    table = model.table

    async def commands(parent, *args):
        try:
            vals = [a.Value if isinstance(a, ua.Variant) else a for a in args]
            if len(vals) != 3 or not _finite(*vals):
                return await refuse(ua.StatusCodes.BadInvalidArgument, 3, None,
                                    "Commands takes three finite numbers: pitch_deg, roll_deg, payload_kg")
            p_deg, r_deg, payload = (float(v) for v in vals)
            if not 0.0 <= payload <= 1e5:
                return await refuse(ua.StatusCodes.BadOutOfRange, 3, 2,
                                    f"payload_kg {payload:g} must be within [0, 100000] kg")
            for i, (axis, v) in enumerate((("pitch", p_deg), ("roll", r_deg))):
                if not abs(v) <= table.angle_limit_deg + 1e-9:
                    return await refuse(ua.StatusCodes.BadOutOfRange, 3, i,
                                        f"{axis} target {v:+.4f} deg is beyond ±{table.angle_limit_deg:g} deg")
            (row,) = command_rows([[p_deg, r_deg]], model, mode, payload)
            if row["status"] != "ok":
                return await refuse(ua.StatusCodes.BadOutOfRange, 3, None, row["reason"])
            return await ok(row[c] for c in SETPOINT_COLUMNS)
        except Exception as exc:        # a defect: a status, never a crashed server
            return _refused(ua.StatusCodes.BadInternalError, len(args), None, f"{type(exc).__name__}: {exc}")

    plant = model.plant_params()

    async def predict(parent, *args):
        try:
            vals = [a.Value if isinstance(a, ua.Variant) else a for a in args]
            if len(vals) != 5 or not _finite(*vals):
                return await refuse(ua.StatusCodes.BadInvalidArgument, 5, None,
                                    "Predict takes five finite numbers: the four cylinder lengths [mm], payload_kg")
            s = [float(v) for v in vals[:4]]
            payload = float(vals[4])
            for i, name in enumerate(SETPOINT_COLUMNS):
                g = table.layers["pitch" if "pitch" in name else "roll"]
                if not g.end_stop_min_mm <= s[i] <= g.end_stop_max_mm:
                    return await refuse(ua.StatusCodes.BadOutOfRange, 5, i,
                                        f"{name} {s[i]:.4f} mm is outside the end stops [{g.end_stop_min_mm:.1f}, "
                                        f"{g.end_stop_max_mm:.1f}] mm")
            if not 0.0 <= payload <= 1e5:
                return await refuse(ua.StatusCodes.BadOutOfRange, 5, 4,
                                    f"payload_kg {payload:g} must be within [0, 100000] kg")
            pitch, roll = pose_rad(*s, plant, payload, table.pitch, table.roll)
            return await ok((math.degrees(pitch), math.degrees(roll)))
        except Exception as exc:
            return _refused(ua.StatusCodes.BadInternalError, len(args), None, f"{type(exc).__name__}: {exc}")

    def arg(name, doc):
        a = ua.Argument()
        a.Name, a.DataType, a.ValueRank = name, ua.NodeId(ua.ObjectIds.Double), -1
        a.Description = ua.LocalizedText(doc)
        return a

    nodes["Commands"] = await hltst.add_method(
        nid("Commands"), ua.QualifiedName("Commands", ns), commands,
        [arg("pitch_deg", "target pitch [deg]"), arg("roll_deg", "target roll [deg]"),
         arg("payload_kg", "payload [kg] (the load_aware mode's estimate)")],
        [arg(c, "cylinder set point [mm]") for c in SETPOINT_COLUMNS])
    nodes["Predict"] = await hltst.add_method(
        nid("Predict"), ua.QualifiedName("Predict", ns), predict,
        [arg(c, "actual cylinder length [mm]") for c in SETPOINT_COLUMNS] + [arg("payload_kg", "payload [kg]")],
        [arg("pitch_deg", "predicted pitch [deg]"), arg("roll_deg", "predicted roll [deg]")])
    m = await hltst.add_object(nid("Model"), ua.QualifiedName("Model", ns))
    values = {"Table": table.name, "Source": model.source or "given on the command line", "Kind": model.model,
              "Mode": mode, "DeltaR4_mm": model.delta_r4_mm, "DeltaR5_mm": model.delta_r5_mm,
              "DeltaR4_CI95_mm": list(model.ci95_mm[0]), "DeltaR5_CI95_mm": list(model.ci95_mm[1]),
              "Compliance_mm_per_kg": float(model.compliance_mm_per_kg or 0.0)}
    for name, v in values.items():
        vt = ua.VariantType.String if isinstance(v, str) else ua.VariantType.Double
        nodes[f"Model.{name}"] = await m.add_variable(nid(f"Model.{name}"), ua.QualifiedName(name, ns),
                                                      ua.Variant([float(x) for x in v] if isinstance(v, list) else v,
                                                                 vt))
    return nodes


SHADOW_DOUBLES = ("Time_s", "PitchMeasured_deg", "PitchPredicted_deg", "PitchResidual_deg", "RollMeasured_deg",
                  "RollPredicted_deg", "RollResidual_deg", "DeltaR4_mm", "DeltaR5_mm", "LastDriftTo_mm")


async def add_shadow(server, ns: int, parent) -> dict:
    """HLTST/Shadow: the live residuals and drift events of ``twin shadow --opcua … --serve-opcua``."""
    from asyncua import ua

    sh = await parent.add_object(ua.NodeId("HLTST.Shadow", ns), ua.QualifiedName("Shadow", ns))
    nodes = {}
    for name in SHADOW_DOUBLES:
        nodes[name] = await sh.add_variable(ua.NodeId(f"HLTST.Shadow.{name}", ns), ua.QualifiedName(name, ns),
                                            ua.Variant(math.nan, ua.VariantType.Double))
    nodes["Samples"] = await sh.add_variable(ua.NodeId("HLTST.Shadow.Samples", ns), ua.QualifiedName("Samples", ns),
                                             ua.Variant(0, ua.VariantType.UInt64))
    nodes["DriftEvents"] = await sh.add_variable(ua.NodeId("HLTST.Shadow.DriftEvents", ns),
                                                 ua.QualifiedName("DriftEvents", ns),
                                                 ua.Variant(0, ua.VariantType.UInt32))
    for name in ("LastDriftEvent", "LastDriftParameter"):
        nodes[name] = await sh.add_variable(ua.NodeId(f"HLTST.Shadow.{name}", ns), ua.QualifiedName(name, ns),
                                            ua.Variant("", ua.VariantType.String))
    return nodes


class ShadowPublisher:
    """The live values of a shadow stream to HLTST/Shadow of a ``ServerThread``: ``feed(grid rows, their
    timestamps)`` after each batch of samples (the residuals come from the twin's prediction, the SwingTable FMU
    stepped sample by sample: ``field.follow.LivePredictor``), ``event(ev)``, ``estimate(e)``. Writes are queued
    to the server's loop and never wait for it."""

    def __init__(self, thread: ServerThread, nodes: dict, model, fmu_path):
        from ..field.follow import LivePredictor

        self.thread, self.nodes = thread, nodes
        self.ts_of = []
        self.samples = 0
        self.events = 0
        self.predictor = LivePredictor(model, fmu_path, self._observer)
        self.pending = []

    def _observer(self, growing, pred):
        pub = self

        class Obs:
            def on_start(self, master):
                self.on_step(master)

            def on_step(self, master):
                k = master.step_index
                row = growing.rows[k]
                if math.isnan(row[6]):
                    return          # a missing sample (gap): nothing measured, nothing served
                p = math.degrees(master.values[pred["pitch"]])
                r = math.degrees(master.values[pred["roll"]])
                pub.samples += 1
                pub.pending.append((pub.ts_of[k], {"Time_s": row[0], "PitchMeasured_deg": row[6],
                                                   "PitchPredicted_deg": p, "PitchResidual_deg": row[6] - p,
                                                   "RollMeasured_deg": row[7], "RollPredicted_deg": r,
                                                   "RollResidual_deg": row[7] - r}, pub.samples))

            def on_end(self, master, status):
                pass

            def close(self, status):
                pass

        return Obs()

    def feed(self, grid_rows: list, grid_ts: list) -> None:
        """Step the prediction through the grid's new rows (``grid_ts``: each row's SourceTimestamp [µs], None for
        a missing sample) and serve what they give."""
        self.ts_of = grid_ts
        self.predictor.feed(grid_rows)
        if self.pending:
            batch, self.pending = self.pending, []
            self.thread.run(self._write(batch))

    async def _write(self, batch) -> None:
        import datetime as dt

        from asyncua import ua

        iserver = self.thread.server.iserver
        for ts_us, values, n in batch:
            ts = dt.datetime.fromtimestamp(ts_us / 1e6, dt.timezone.utc) if ts_us is not None else None
            for name, v in values.items():
                await iserver.write_attribute_value(self.nodes[name].nodeid, ua.DataValue(
                    ua.Variant(float(v), ua.VariantType.Double), SourceTimestamp=ts))
            await iserver.write_attribute_value(self.nodes["Samples"].nodeid, ua.DataValue(
                ua.Variant(n, ua.VariantType.UInt64), SourceTimestamp=ts))

    def event(self, ev: dict) -> None:
        from ..field.shadow import drift_line

        self.events += 1
        self.thread.run(self._strings({"LastDriftEvent": drift_line(ev), "LastDriftParameter": ev["parameter"]},
                                      {"LastDriftTo_mm": ev["to_mm"]}, self.events))

    def estimate(self, e: dict) -> None:
        self.thread.run(self._strings({}, {"DeltaR4_mm": e["delta_r4_mm"], "DeltaR5_mm": e["delta_r5_mm"]}, None))

    async def _strings(self, strings: dict, doubles: dict, events) -> None:
        from asyncua import ua

        iserver = self.thread.server.iserver
        for name, v in strings.items():
            await iserver.write_attribute_value(self.nodes[name].nodeid,
                                                ua.DataValue(ua.Variant(v, ua.VariantType.String)))
        for name, v in doubles.items():
            await iserver.write_attribute_value(self.nodes[name].nodeid,
                                                ua.DataValue(ua.Variant(float(v), ua.VariantType.Double)))
        if events is not None:
            await iserver.write_attribute_value(self.nodes["DriftEvents"].nodeid,
                                                ua.DataValue(ua.Variant(events, ua.VariantType.UInt32)))

    def close(self) -> None:
        self.predictor.close("ok")
