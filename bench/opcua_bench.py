"""Live shadow over OPC UA: how many samples per second `twin shadow --opcua` takes with none lost.

A separate server process (asyncua, 127.0.0.1) plays a controller: 7 Double nodes, every value of a sample with
one SourceTimestamp (samples stamped 10 ms apart, a table moving between settled poses), published at a given
number of samples per second once the shadow subscribes. `twin shadow --opcua` (the real CLI, in its own
process, logging on) follows it; a rate is sustained when every sample published is used and no gap is stated.
Rates are tried in increasing order until one loses samples; the figure is the highest rate sustained, as the
server achieved it (samples ÷ its wall time of publishing: the server may not keep the rate asked for; wall
clock). The server keeps 1000 values a node between publications, so a shadow that falls behind loses samples
once it is 1000 samples late: a rate above what the shadow sustains loses within the 3 s a rate lasts.

    python3 -m bench.opcua_bench [--quick] [--json]
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FULL_RATES = (250, 500, 1000, 1500, 2000)
QUICK_RATES = (250, 500, 1000)
SECONDS = 3.0                 # published per rate

_SERVER = r"""
import asyncio, datetime as dt, math, os, sys, time
from asyncua import Server, ua
port, rate, n, ready = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
COLS = ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm", "payload_kg",
        "pitch_measured_deg", "roll_measured_deg")

def sample(k):
    pose = (k // 60) % 5                        # 0.6 s poses at 100 Hz, moving 0.1 s between them
    s4, s5 = 180.0 + 4.0 * (pose - 2), 155.0 + 3.0 * ((pose * 3) % 5 - 2)
    frac = min(1.0, (k % 60) / 10.0)
    prev = ((k // 60) - 1) % 5
    p4, p5 = 180.0 + 4.0 * (prev - 2), 155.0 + 3.0 * ((prev * 3) % 5 - 2)
    a, b = p4 + (s4 - p4) * frac, p5 + (s5 - p5) * frac
    return (a, a, b, b, 0.0, (a - 180.0) * 0.2, (b - 155.0) * 0.2)

async def main():
    server = Server()
    await server.init()
    server.set_endpoint(f"opc.tcp://127.0.0.1:{port}")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    ns = await server.register_namespace("urn:bench:controller")
    obj = await server.nodes.objects.add_object(ns, "Ctl")
    nodes = [await obj.add_variable(ua.NodeId(f"Ctl.{c}", ns), c, 0.0) for c in COLS]
    iserver = server.iserver
    await server.start()
    open(ready, "w").write("ready")
    subs = iserver.subscription_service.subscriptions
    deadline = time.monotonic() + 120
    while sum(len(s.monitored_item_srv._monitored_items) for s in list(subs.values())) < len(nodes):
        if time.monotonic() > deadline:
            os._exit(1)
        await asyncio.sleep(0.01)
    t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    wall0 = time.monotonic()
    for k in range(n):
        due = wall0 + k / rate
        while (now := time.monotonic()) < due:
            await asyncio.sleep(min(due - now, 0.002))
        ts = t0 + dt.timedelta(microseconds=10000 * k)
        for node, v in zip(nodes, sample(k)):
            await iserver.write_attribute_value(node.nodeid, ua.DataValue(ua.Variant(v, ua.VariantType.Double),
                                                                          SourceTimestamp=ts, ServerTimestamp=ts))
        await asyncio.sleep(0)          # a server behind its pace still publishes (its loop must run)
    print(f"published {n} in {time.monotonic() - wall0:.3f} s", flush=True)
    await asyncio.sleep(0.5)
    os._exit(0)

asyncio.run(main())
"""

NODES = "[nodes]\n" + "".join(f'{c} = "nsu=urn:bench:controller;s=Ctl.{c}"\n' for c in (
    "len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm", "payload_kg",
    "pitch_measured_deg", "roll_measured_deg")) + "\n[sampling]\nrate_hz = 100\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def trial(rate: float, n: int, work: Path) -> dict:
    """One rate: the server publishes n samples at ``rate``/s; what the shadow used."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    port = _free_port()
    ready = work / f"ready-{port}"
    server = subprocess.Popen([sys.executable, "-c", _SERVER, str(port), str(rate), str(n), str(ready)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the bench's OPC UA server did not start")
            time.sleep(0.05)
        nodes = work / "nodes.toml"
        nodes.write_text(NODES)
        shadow = subprocess.run([sys.executable, "-m", "twin.cli", "shadow", "--opcua", f"opc.tcp://127.0.0.1:{port}",
                                 "--nodes", str(nodes), "--idle-s", "3", "--json", "--out", str(work / f"out-{port}")],
                                env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
        published = server.communicate(timeout=30)[0]
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    if shadow.returncode != 0:
        raise RuntimeError(f"twin shadow --opcua failed: {shadow.stderr[-1000:]}")
    r = json.loads(shadow.stdout)
    s = r["stream"]
    pub_s = float(published.split(" in ")[1].split()[0]) if " in " in published else None
    return {"rate": rate, "published": n, "used": s["counts"]["used"], "gaps": len(s["gaps"]),
            "missing": s["missing_samples"], "publish_s": pub_s,
            "achieved_per_s": n / pub_s if pub_s else None,     # the server's own pace (it may fall behind)
            "lost_none": s["counts"]["used"] == n and not s["gaps"]}


def bench_opcua(quick: bool = False) -> dict:
    rates = QUICK_RATES if quick else FULL_RATES
    trials = []
    with tempfile.TemporaryDirectory(prefix="opcua-bench-") as tmp:
        for rate in rates:
            t = trial(float(rate), int(rate * SECONDS), Path(tmp))
            trials.append(t)
            if not t["lost_none"]:
                break
    sustained = max((t["achieved_per_s"] or t["rate"] for t in trials if t["lost_none"]), default=0.0)
    out = {"opcua_samples_per_s": float(sustained), "opcua_values_per_sample": 7,
           "opcua_trials": [{k: v for k, v in t.items()} for t in trials]}
    first_lost = next((t for t in trials if not t["lost_none"]), None)
    if first_lost is not None:
        out["opcua_first_lossy_rate"] = first_lost["rate"]
    # no rate lost a sample: the figure is where the server stopped keeping up, a lower bound of the shadow's
    out["opcua_limited_by_server"] = first_lost is None
    return out


if __name__ == "__main__":
    res = bench_opcua("--quick" in sys.argv)
    print(json.dumps(res, indent=2) if "--json" in sys.argv else res)
