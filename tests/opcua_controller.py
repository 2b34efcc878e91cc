"""A table's controller played by the tests' own OPC UA server (asyncua), run as a separate process.

    python3 tests/opcua_controller.py RECORD.csv PORT RATE_HZ [--speed F] [--prefix P] [--ns-uri URI]
        [--start N] [--stop N] [--t0-us US] [--pause-at N --pause-s S] [--bad-at N] [--nan-at N]
        [--repeat-at N] [--wrong-type COL] [--linger-s S] [--ready FILE] [--wait-subscriber]

It publishes a record's samples (CSV of twin shadow's columns) at RATE_HZ on its own node ids
(``ns=<its namespace>;s=<prefix>.<name>``, names unlike any the twin uses), every value of one sample with one
SourceTimestamp (start time + k / RATE_HZ), F times faster than real time (default 1), and ends after the last
sample. Faults on request: a sample whose first length has a Bad status (``--bad-at``), or is NaN
(``--nan-at``); a sample written again with its timestamp and values changed by 0.001 (``--repeat-at``); a
column as an Int32 node (``--wrong-type payload_kg``: a wrong data type on purpose). ``--start``/``--stop``
publish a slice of the record, so a test can stop this server and start another one at the same port
mid-stream (a restart); ``--t0-us`` fixes the first timestamp so the second server continues the first one's
time line. ``--ready FILE`` is written once the server listens; ``--wait-subscriber`` starts publishing only
once a client monitors every node (a real controller publishes all along; the tests want every sample).
"""
import argparse
import asyncio
import csv
import datetime as dt
import os
import sys
import time

from asyncua import Server, ua

NAMES = {"len_pitch_side1_mm": "PitchCylA.Len", "len_pitch_side2_mm": "PitchCylB.Len",
         "len_roll_side1_mm": "RollCylA.Len", "len_roll_side2_mm": "RollCylB.Len", "payload_kg": "Load.Mass",
         "pitch_measured_deg": "Tilt.X", "roll_measured_deg": "Tilt.Y"}


async def main(a) -> None:
    rows = list(csv.DictReader(open(a.record)))
    server = Server()
    await server.init()
    server.set_endpoint(f"opc.tcp://127.0.0.1:{a.port}/ctl")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    ns = await server.register_namespace(a.ns_uri)
    obj = await server.nodes.objects.add_object(ns, a.prefix)
    nodes = {}
    for col, name in NAMES.items():
        vt = ua.VariantType.Int32 if col == a.wrong_type else ua.VariantType.Double
        init = 0 if vt == ua.VariantType.Int32 else 0.0
        nodes[col] = await obj.add_variable(ua.NodeId(f"{a.prefix}.{name}", ns), name, ua.Variant(init, vt))
    iserver = server.iserver
    await server.start()
    if a.ready:
        open(a.ready, "w").write("ready\n")
    if a.wait_subscriber:          # publish once a client monitors every node (a deterministic test)
        subs = iserver.subscription_service.subscriptions
        deadline = time.monotonic() + 90
        while sum(len(s.monitored_item_srv._monitored_items) for s in list(subs.values())) < len(nodes):
            if time.monotonic() > deadline:          # nobody came: a test that failed; end
                os._exit(1)
            await asyncio.sleep(0.01)
    t0 = dt.datetime.fromtimestamp(a.t0_us / 1e6, dt.timezone.utc) if a.t0_us else \
        dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    stop = len(rows) if a.stop is None else min(a.stop, len(rows))
    pace = a.rate * a.speed                   # samples per wall-clock second
    wall0 = time.monotonic() - a.start / pace
    for k in range(a.start, stop):
        due = wall0 + k / pace
        while (now := time.monotonic()) < due:
            await asyncio.sleep(min(due - now, 0.002))
        if k == a.pause_at:
            await asyncio.sleep(a.pause_s)
        ts = t0 + dt.timedelta(microseconds=round(k * 1e6 / a.rate))
        for again in range(2 if k == a.repeat_at else 1):
            for col, node in nodes.items():
                v = float(rows[k][col]) + 0.001 * again     # a server notifies a rewrite only if something changed
                status = ua.StatusCode(ua.StatusCodes.Good)
                if col == "len_pitch_side1_mm" and k == a.bad_at:
                    status = ua.StatusCode(ua.StatusCodes.BadSensorFailure)
                if col == "len_pitch_side1_mm" and k == a.nan_at:
                    v = float("nan")
                variant = ua.Variant(int(round(v)), ua.VariantType.Int32) if col == a.wrong_type else \
                    ua.Variant(v, ua.VariantType.Double)
                await iserver.write_attribute_value(node.nodeid, ua.DataValue(variant, StatusCode=status,
                                                                              SourceTimestamp=ts, ServerTimestamp=ts))
        await asyncio.sleep(0)          # a server behind its pace still publishes (its loop must run)
    await asyncio.sleep(a.linger_s)
    try:
        await asyncio.wait_for(server.stop(), 3.0)
    finally:
        os._exit(0)                 # the server and its connections end with the process


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("record")
    p.add_argument("port", type=int)
    p.add_argument("rate", type=float)
    p.add_argument("--prefix", default="Cell7.Tilter")
    p.add_argument("--ns-uri", default="urn:tests:held-out-controller")
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--stop", type=int, default=None)
    p.add_argument("--t0-us", type=int, default=0)
    p.add_argument("--pause-at", type=int, default=-1)
    p.add_argument("--pause-s", type=float, default=0.0)
    p.add_argument("--bad-at", type=int, default=-1)
    p.add_argument("--nan-at", type=int, default=-1)
    p.add_argument("--repeat-at", type=int, default=-1)
    p.add_argument("--wrong-type", default=None)
    p.add_argument("--linger-s", type=float, default=0.5)
    p.add_argument("--ready", default=None)
    p.add_argument("--wait-subscriber", action="store_true")
    p.add_argument("--speed", type=float, default=1.0)
    asyncio.run(main(p.parse_args()))
    sys.exit(0)
